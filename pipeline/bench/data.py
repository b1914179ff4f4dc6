"""Seeded synthetic data for the benchmarks: the paper's motion clouds.

Frames and units: metres, radians. `X` is the eye-in-hand unknown `T_tcp_cam`; motions obey
`A_i X = X B_i` exactly before noise. Twists are `[omega; v]` (pipeline.core.se3).

The paper's experiment (the new mean's paper, see docs/solvers.md) does not state units, sample
counts or noise levels, so every setting below is a parameter with a documented default; the
defaults are a typical calibration cloud (tens of degrees of rotation spread, a decimetre of
translation spread) with camera-grade sensor noise.

Paper cloud (`PaperDataConfig`, `make_paper_data`):
  B_i = B_0 exp(xi_i),  xi_i = L z_i,  L = blockdiag(Q diag(rot_sigma_rad), Q diag(trans_sigma_m))
  z_i has independent unit-variance components, either standard normal or uniform on
  [-sqrt(3), sqrt(3)] (the same variance, hence the same covariance L L^T for both data sets);
  Q = exp(skew(cov_axes_rotvec)) turns the principal axes away from the coordinate axes.
  Optional AR(1) correlation along the sequence (`sequence_rho`, 0 = independent samples) keeps the
  marginal covariance; it makes a time shift of the B sequence a gradual, not total, loss of pairing.
  A_i = X B_i inv(X) (exact), then sensor noise on B: B_i <- B_i exp(eta_i), eta_i ~ N(0,
  diag(noise_rot_rad^2 I3, noise_trans_m^2 I3)).

Asynchronous robot/camera streams come from pipeline.sim.streams (the association benchmark's
time-offset section).

Image sets for `handeye bench pipeline` (`bench_configs`): the committed eye-in-hand example and a
set rendered by pipeline.sim.simulate (`ensure_dataset`, made once and kept in the output folder).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.fileio import write_text_atomic
from pipeline.core.se3 import inv, make_T, se3_exp, so3_exp
from pipeline.core.setup import Setup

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



# ------------------------------------------------------------------------------ image sets

def ensure_dataset(out_dir: str | os.PathLike, n: int = 30, size: tuple[int, int] = (1280, 720),
                   seed: int = 0) -> Path:
    """The rendered set in `out_dir/dataset` (made once; remade when n, size or seed differ)."""
    d = Path(out_dir) / "dataset"
    meta = {"n": int(n), "size": [int(size[0]), int(size[1])], "seed": int(seed)}
    mp = d / "bench_meta.json"
    try:
        ok = (json.loads(mp.read_text()) == meta and (d / "config.yaml").is_file()
              and len(list((d / "images").glob("*.png"))) == n)
    except (OSError, ValueError):
        ok = False
    if not ok:
        # cv2 and scipy: only a set still to render needs the simulator.
        from pipeline.sim.simulate import default_camera, simulate_dataset

        if d.exists():
            shutil.rmtree(d)
        simulate_dataset(d, seed=seed, setup=Setup.EYE_IN_HAND, n=n, render=True,
                         camera=default_camera(int(size[0]), int(size[1])), config_camera=False)
        write_text_atomic(mp, json.dumps(meta))
    return d


def example_config() -> Path | None:
    """The committed eye-in-hand example's config, where the repository is at hand."""
    p = Path(__file__).resolve().parents[2] / "examples" / "eye_in_hand" / "config.yaml"
    return p if p.is_file() else None


def bench_configs(out_dir: str | os.PathLike, which: str = "both", n: int = 30) -> dict:
    """{set name: config path} of the sets `--set` chooses: the committed example and/or the
    rendered set (n views 1280x720, rendered into out_dir once and reused)."""
    sets = {}
    if which in ("example", "both"):
        cfg = example_config()
        if cfg is None:
            raise InputError("the committed example (examples/eye_in_hand/config.yaml) is not here; "
                             "run from a checkout or use --set rendered", field="--set")
        sets["example"] = cfg
    if which in ("rendered", "both"):
        sets["rendered"] = ensure_dataset(Path(out_dir), n=n) / "config.yaml"
    return sets
