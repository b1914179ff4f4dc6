"""Seeded synthetic data for the benchmarks: the paper's motion clouds and asynchronous streams.

Frames and units: metres, radians, seconds. `X` is the eye-in-hand unknown `T_tcp_cam`; motions obey
`A_i X = X B_i` exactly before noise. Twists are `[omega; v]` (pipeline.core.se3).

The paper's experiment (spec new-mean.md section 6) does not state units, sample counts or noise
levels, so every setting below is a parameter with a documented default; the defaults are a typical
calibration cloud (tens of degrees of rotation spread, a decimetre of translation spread) with
camera-grade sensor noise.

Paper cloud (`PaperDataConfig`, `make_paper_data`):
  B_i = B_0 exp(xi_i),  xi_i = L z_i,  L = blockdiag(Q diag(rot_sigma_rad), Q diag(trans_sigma_m))
  z_i has independent unit-variance components, either standard normal or uniform on
  [-sqrt(3), sqrt(3)] (the same variance, hence the same covariance L L^T for both data sets);
  Q = exp(skew(cov_axes_rotvec)) turns the principal axes away from the coordinate axes.
  Optional AR(1) correlation along the sequence (`sequence_rho`, 0 = independent samples) keeps the
  marginal covariance; it makes a time shift of the B sequence a gradual, not total, loss of pairing.
  A_i = X B_i inv(X) (exact), then sensor noise on B: B_i <- B_i exp(eta_i), eta_i ~ N(0,
  diag(noise_rot_rad^2 I3, noise_trans_m^2 I3)).

Asynchronous streams (`StreamConfig`, `make_async_streams`): a smooth robot trajectory
T_base_tcp(t) sampled at the robot rate on the robot clock (true time), camera frames at the camera
rate observing T_cam_board = inv(X) inv(T_base_tcp(tau)) T_base_board at true time tau and stamped on
the camera clock t_cam = tau - offset_s + jitter, so that `t_robot = t_cam + offset_s`
(time-alignment.md); a fraction of camera frames dropped at random.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.core.se3 import inv, make_T, se3_exp, so3_exp

DISTRIBUTIONS = ("normal", "uniform")


def T_from_twist_pose(rotvec, t_m) -> np.ndarray:
    """Pose from a rotation vector (rad) and a translation (m)."""
    return make_T(so3_exp(np.asarray(rotvec, float)), np.asarray(t_m, float))


@dataclass(frozen=True)
class PaperDataConfig:
    """Settings of one paper-style data set. Defaults in brackets are the benchmark's defaults.

    n_samples          number of motion pairs (A_i, B_i) in the full data set [1000]
    distribution       "normal" or "uniform" (equal variance) ["normal"]
    rot_sigma_rad      standard deviations of the rotation part of xi along the principal axes
                       [(0.35, 0.20, 0.10) rad, i.e. 20, 11.5, 5.7 deg: clearly distinct eigenvalues]
    trans_sigma_m      same for the translation part [(0.10, 0.06, 0.03) m]
    cov_axes_rotvec    rotation vector turning the principal axes [(0.3, -0.5, 0.2) rad]
    B0_rotvec, B0_t_m  centre of the camera-motion cloud [(0.6, -0.4, 0.9) rad, (0.20, -0.10, 0.30) m]
    X_rotvec, X_t_m    ground-truth X = T_tcp_cam [(0.10, -0.20, 1.50) rad, (0.03, -0.05, 0.10) m]
    noise_rot_rad      sensor noise on B, rotation std per axis [0.1 deg = 0.001745 rad]
    noise_trans_m      sensor noise on B, translation std per axis [0.001 m = 1 mm]
    sequence_rho       AR(1) correlation between consecutive samples [0.0: independent]
    """

    n_samples: int = 1000
    distribution: str = "normal"
    rot_sigma_rad: tuple[float, float, float] = (0.35, 0.20, 0.10)
    trans_sigma_m: tuple[float, float, float] = (0.10, 0.06, 0.03)
    cov_axes_rotvec: tuple[float, float, float] = (0.3, -0.5, 0.2)
    B0_rotvec: tuple[float, float, float] = (0.6, -0.4, 0.9)
    B0_t_m: tuple[float, float, float] = (0.20, -0.10, 0.30)
    X_rotvec: tuple[float, float, float] = (0.10, -0.20, 1.50)
    X_t_m: tuple[float, float, float] = (0.03, -0.05, 0.10)
    noise_rot_rad: float = math.radians(0.1)
    noise_trans_m: float = 0.001
    sequence_rho: float = 0.0

    def __post_init__(self):
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {self.distribution!r}")
        if int(self.n_samples) < 1:
            raise ValueError(f"n_samples must be >= 1, got {self.n_samples}")
        for name in ("rot_sigma_rad", "trans_sigma_m", "cov_axes_rotvec", "B0_rotvec", "B0_t_m",
                     "X_rotvec", "X_t_m"):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 3 finite numbers, got {getattr(self, name)!r}")
        if min(self.rot_sigma_rad) < 0 or min(self.trans_sigma_m) < 0:
            raise ValueError("standard deviations must be >= 0")
        if self.noise_rot_rad < 0 or self.noise_trans_m < 0:
            raise ValueError("noise levels must be >= 0")
        if not -1.0 < self.sequence_rho < 1.0:
            raise ValueError(f"sequence_rho must be in (-1, 1), got {self.sequence_rho}")

    @property
    def X(self) -> np.ndarray:
        return T_from_twist_pose(self.X_rotvec, self.X_t_m)

    @property
    def B0(self) -> np.ndarray:
        return T_from_twist_pose(self.B0_rotvec, self.B0_t_m)

    @property
    def cov_factor(self) -> np.ndarray:
        """L (6x6) with covariance of xi = L L^T."""
        Q = so3_exp(np.asarray(self.cov_axes_rotvec, float))
        L = np.zeros((6, 6))
        L[:3, :3] = Q @ np.diag(self.rot_sigma_rad)
        L[3:, 3:] = Q @ np.diag(self.trans_sigma_m)
        return L

    def describe(self) -> str:
        return (f"n={self.n_samples}, {self.distribution}, rot sigma "
                f"{', '.join(f'{math.degrees(s):.1f}' for s in self.rot_sigma_rad)} deg, trans sigma "
                f"{', '.join(f'{1e3 * s:.0f}' for s in self.trans_sigma_m)} mm, noise on B "
                f"{math.degrees(self.noise_rot_rad):.3g} deg / {1e3 * self.noise_trans_m:.3g} mm "
                f"per axis" + (f", AR(1) rho {self.sequence_rho:g}" if self.sequence_rho else ""))


@dataclass(frozen=True)
class MotionData:
    """Motion pairs with ground truth: A (n,4,4) exact robot motions, B (n,4,4) noisy camera motions,
    B_true the noise-free camera motions, X the ground truth (A_i X = X B_true_i)."""

    A: np.ndarray
    B: np.ndarray
    B_true: np.ndarray
    X: np.ndarray
    config: PaperDataConfig

    def __post_init__(self):
        n = self.A.shape[0]
        if self.A.shape != (n, 4, 4) or self.B.shape != (n, 4, 4) or self.B_true.shape != (n, 4, 4):
            raise ValueError(f"A, B, B_true must be (n,4,4) alike, got {self.A.shape}, "
                             f"{self.B.shape}, {self.B_true.shape}")
        if self.X.shape != (4, 4):
            raise ValueError(f"X must be 4x4, got {self.X.shape}")


def unit_variance(rng: np.random.Generator, shape, distribution: str) -> np.ndarray:
    """Independent zero-mean, unit-variance draws: standard normal, or uniform on +-sqrt(3)."""
    if distribution == "normal":
        return rng.standard_normal(shape)
    if distribution == "uniform":
        s3 = math.sqrt(3.0)
        return rng.uniform(-s3, s3, shape)
    raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")


def sample_twists(cfg: PaperDataConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, 6) twists xi_i with covariance L L^T (and AR(1) correlation along i if asked)."""
    z = unit_variance(rng, (cfg.n_samples, 6), cfg.distribution)
    if cfg.sequence_rho:
        # z_i = rho z_{i-1} + sqrt(1 - rho^2) e_i keeps unit variance per component
        rho, c = cfg.sequence_rho, math.sqrt(1.0 - cfg.sequence_rho ** 2)
        out = np.empty_like(z)
        out[0] = z[0]
        for i in range(1, len(z)):
            out[i] = rho * out[i - 1] + c * z[i]
        z = out
    return z @ cfg.cov_factor.T


def sensor_noise(T: np.ndarray, noise_rot_rad: float, noise_trans_m: float,
                 rng: np.random.Generator) -> np.ndarray:
    """T_i exp(eta_i) with eta_i ~ N(0, diag(noise_rot^2 I3, noise_trans^2 I3)) (body frame)."""
    n = T.shape[0]
    eta = rng.standard_normal((n, 6)) * np.r_[[noise_rot_rad] * 3, [noise_trans_m] * 3]
    return T @ se3_exp(eta)


def make_paper_data(cfg: PaperDataConfig, rng: np.random.Generator) -> MotionData:
    """The paper's data set: B_i = B_0 exp(xi_i), A_i = X B_i inv(X), noise applied to B."""
    X = cfg.X
    B_true = cfg.B0 @ se3_exp(sample_twists(cfg, rng))
    A = X @ B_true @ inv(X)
    B = sensor_noise(B_true, cfg.noise_rot_rad, cfg.noise_trans_m, rng)
    return MotionData(A=A, B=B, B_true=B_true, X=X, config=cfg)


def trial_rng(seed: int, *keys: int) -> np.random.Generator:
    """An independent, reproducible generator for one (seed, key...) combination."""
    return np.random.default_rng([int(seed)] + [int(k) for k in keys])


# ------------------------------------------------------------------------ asynchronous streams

@dataclass(frozen=True)
class StreamConfig:
    """One simulated capture: robot log + camera frames on two clocks. Defaults in brackets.

    robot_hz           robot sample rate, on the robot clock [125 Hz; UR e-series / Panda: 500]
    camera_hz          camera frame rate [30 Hz]
    offset_s           clock offset, t_robot = t_cam + offset_s [0.05 s]
    jitter_s           std of Gaussian jitter of the camera stamps [0.002 s]
    drop_fraction      fraction of camera frames dropped at random [0.10]
    duration_s         length of the robot log [20 s]; camera frames cover it minus `margin_s`
    margin_s           camera frames start/stop this far inside the robot log [0.5 s]
    rot_amp_rad        amplitudes of the rotation sinusoids per axis [(0.45, 0.35, 0.5) rad]
    trans_amp_m        amplitudes of the translation sinusoids per axis [(0.12, 0.10, 0.08) m]
    freqs_hz           base frequencies of the 6 components [(0.11, 0.07, 0.13, 0.05, 0.09, 0.06)]
    noise_rot_rad      camera pose noise, rotation std per axis [0.05 deg]
    noise_trans_m      camera pose noise, translation std per axis [0.0005 m]
    X_rotvec, X_t_m    ground-truth X = T_tcp_cam (as PaperDataConfig)
    """

    robot_hz: float = 125.0
    camera_hz: float = 30.0
    offset_s: float = 0.05
    jitter_s: float = 0.002
    drop_fraction: float = 0.10
    duration_s: float = 20.0
    margin_s: float = 0.5
    rot_amp_rad: tuple[float, float, float] = (0.45, 0.35, 0.5)
    trans_amp_m: tuple[float, float, float] = (0.12, 0.10, 0.08)
    freqs_hz: tuple[float, ...] = (0.11, 0.07, 0.13, 0.05, 0.09, 0.06)
    noise_rot_rad: float = math.radians(0.05)
    noise_trans_m: float = 0.0005
    X_rotvec: tuple[float, float, float] = (0.10, -0.20, 1.50)
    X_t_m: tuple[float, float, float] = (0.03, -0.05, 0.10)

    def __post_init__(self):
        if self.robot_hz <= 0 or self.camera_hz <= 0:
            raise ValueError("rates must be > 0")
        if not 0 <= self.drop_fraction < 1:
            raise ValueError(f"drop_fraction must be in [0, 1), got {self.drop_fraction}")
        if self.duration_s <= 2 * self.margin_s + abs(self.offset_s):
            raise ValueError("duration_s too short for the margins and the offset")
        if len(self.freqs_hz) != 6:
            raise ValueError("freqs_hz needs 6 numbers")

    @property
    def X(self) -> np.ndarray:
        return T_from_twist_pose(self.X_rotvec, self.X_t_m)


@dataclass(frozen=True)
class AsyncStreams:
    """Robot samples (t_robot_s on the robot clock, T_base_tcp) and camera frames (t_cam_s on the
    camera clock, T_cam_board), with the ground truth X, T_base_board and offset_s."""

    t_robot_s: np.ndarray
    T_base_tcp: np.ndarray
    t_cam_s: np.ndarray
    T_cam_board: np.ndarray
    X: np.ndarray
    T_base_board: np.ndarray
    offset_s: float
    true_cam_time_s: np.ndarray = field(repr=False, default=None)
    config: StreamConfig | None = None

    def __post_init__(self):
        if len(self.t_robot_s) != len(self.T_base_tcp) or len(self.t_cam_s) != len(self.T_cam_board):
            raise ValueError("stamps and poses must have equal lengths")


def trajectory(cfg: StreamConfig, phases: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Smooth T_base_tcp(t): a centre pose times exp of a sum of two sinusoids per twist component,
    so the angular speed varies (what cross-correlation of speeds needs)."""
    amp = np.r_[cfg.rot_amp_rad, cfg.trans_amp_m]
    f = np.asarray(cfg.freqs_hz, float)
    t = np.asarray(t, float)[:, None]
    xi = amp * (0.7 * np.sin(2 * np.pi * f * t + phases[:6])
                + 0.3 * np.sin(2 * np.pi * 2.7 * f * t + phases[6:]))
    centre = T_from_twist_pose((math.pi, 0.0, 0.0), (0.45, 0.10, 0.55))  # tool pointing down
    return centre @ se3_exp(xi)


def make_async_streams(cfg: StreamConfig, rng: np.random.Generator) -> AsyncStreams:
    X = cfg.X
    phases = rng.uniform(0, 2 * np.pi, 12)
    t_robot = np.arange(0.0, cfg.duration_s, 1.0 / cfg.robot_hz)
    T_base_tcp = trajectory(cfg, phases, t_robot)
    # Camera frames at true times tau inside the log, with an offset-sized safety margin.
    lo = cfg.margin_s + max(0.0, cfg.offset_s)
    hi = cfg.duration_s - cfg.margin_s + min(0.0, cfg.offset_s)
    tau = np.arange(lo, hi, 1.0 / cfg.camera_hz) + rng.uniform(0, 1.0 / cfg.camera_hz)
    tau = tau[tau < hi]
    keep = rng.random(len(tau)) >= cfg.drop_fraction
    tau = tau[keep]
    # Board half a metre below the centre tool pose, seen by the camera.
    T_cam_board0 = T_from_twist_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.5))
    T_base_board = trajectory(cfg, phases, np.array([0.0]))[0] @ X @ T_cam_board0
    T_cam_board = inv(X) @ inv(trajectory(cfg, phases, tau)) @ T_base_board
    T_cam_board = sensor_noise(T_cam_board, cfg.noise_rot_rad, cfg.noise_trans_m, rng)
    # Camera clock: t_robot = t_cam + offset  ->  t_cam = tau - offset; jitter on the stamps only.
    t_cam = tau - cfg.offset_s + rng.standard_normal(len(tau)) * cfg.jitter_s
    order = np.argsort(t_cam, kind="stable")  # jitter can swap neighbours at high rates
    return AsyncStreams(t_robot_s=t_robot, T_base_tcp=T_base_tcp, t_cam_s=t_cam[order],
                        T_cam_board=T_cam_board[order], X=X, T_base_board=T_base_board,
                        offset_s=cfg.offset_s, true_cam_time_s=tau[order], config=cfg)
