"""Which interpretation of the pose files makes the data consistent?

The classic hand-eye failures are conventions: inverted robot poses, eye-in-hand vs eye-to-hand,
rotation vector vs Euler vs quaternion order, millimetres vs metres.  Where the files or the
options leave room, every candidate interpretation is solved and scored, and the one under which the
data are consistent is kept, with the evidence (each candidate's cost).

Frames and units: robot poses `T_base_tcp`, camera poses `T_cam_board`, metres.  The data obey
`P[i] @ X @ C[i] = const` with `C = T_cam_board` and `P = T_base_tcp` (eye-in-hand) or
`P = inv(T_base_tcp)` (eye-to-hand).  Two ambiguities are exact, whatever the data:
 - the setup against the robot file's direction: (eye-to-hand, file holds T_base_tcp) and
   (eye-in-hand, file holds T_tcp_base) are the same equations, so one of the two comes from the
   user or the default (a robot file holds T_base_tcp);
 - inverting both sides: `P X C = W` <=> `inv(P) W inv(C) = X`, which only swaps X with the board's
   world pose.  The camera direction settles it: cheirality (the board in view of the camera in
   nearly every T_cam_board, `camera_direction_prior`) fixes it where the rows are board poses
   with the board in view; elsewhere (a trajectory whose origin is not the board, a target out of
   view in most rows) it is a tie: the default T_cam_board is kept and said (`ties`).
A mis-ordered quaternion is a constant times the *inverse* rotation, so rotations alone cannot tell
it from an inverted pose; translations can, hence every candidate is scored on both.

Scoring, scale-free so that no interpretation wins by shrinking the numbers (radians read as degrees
shrink every rotation and its residual alike; millimetres read as metres do the same to
translations): for each robot/camera rotation form and each direction of `P` and of `C`, X is solved
(Kronecker two-step by default) and the cost is
    (median AX=XB rotation residual + median spread of the board's world orientation)
        / median robot motion angle
  + min over the allowed units of (median AX=XB translation residual + median spread of the
        board's world position) / geometric mean of the robot and camera motion translations.
The data fix only the *ratio* of the two files' units (m/m and mm/mm score the same); the absolute
scale comes from the options, the format or the magnitudes (a clear magnitude guess is kept fixed).

A choice the options do not fix is refused (InputError, exit 2) when the runner-up costs less than
`ambiguity_ratio` times the best (plus a small floor), unless the column names (rx,ry,rz = rotation
vector) settle a near-tie of rotation forms.  An explicit option that the data contradict (the best
candidate it allows costs more than `contradiction_ratio` times the best with everything free) is
obeyed with a loud warning carrying the figures.  When every interpretation is degenerate the
solver's SolveError (exit 3) is raised, not a guess.

Pure core `check_conventions` (arrays in, `ConventionReport` out) + shell `check_series` (re-reads the
files under the alternative rotation forms).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import HandEyeError, InputError, SolveError
from pipeline.core.motion import camera_motions, robot_motions
from pipeline.core.setup import Setup
from pipeline.poses.readers import read_rotation_forms
from pipeline.poses.records import UNITS, PoseSeries
from pipeline.solve.axxb import rotation_axis_scatter, solve_axxb

AMBIGUITY_RATIO = 1.5
REL_FLOOR = 0.002
CONTRADICTION_RATIO = 2.0
MAX_MOTIONS = 1500
_INF = float("inf")


@dataclass(frozen=True)
class Candidate:
    """One stage-1 interpretation (rotation form of each file, whether P is the robot file's
    inverse, whether the camera file holds T_board_cam) and its scale-free figures: `rot_deg`,
    `board_rot_deg` (medians, degrees) over robot motions of `motion_deg`, `rot_rel` their sum
    over it, `units` {"robot/camera" units: {trans_rel, board_trans_rel, cost}}, `trans_rel_best`
    the best allowed one, `cost` (allowed units) and `cost_any_units`; `error` where X was not
    found; `chosen` whether it is in the class the check kept (None before the choice)."""

    robot_rotation: str
    camera_rotation: str
    robot_side_inverse: bool
    camera_inverted: bool
    cost: float = _INF
    cost_any_units: float = _INF
    units: dict = field(default_factory=dict)
    rot_deg: float | None = None
    board_rot_deg: float | None = None
    motion_deg: float | None = None
    rot_rel: float | None = None
    trans_rel_best: float | None = None
    error: str | None = None
    chosen: bool | None = None

    def as_dict(self) -> dict:
        """The result file's row (keys in the order it has always had)."""
        out = {"robot_rotation": self.robot_rotation, "camera_rotation": self.camera_rotation,
               "robot_side_inverse": self.robot_side_inverse,
               "camera_inverted": self.camera_inverted}
        if self.rot_rel is None:
            out.update(error=self.error, cost=self.cost, units=self.units)
        else:
            out.update(rot_deg=self.rot_deg, board_rot_deg=self.board_rot_deg,
                       motion_deg=self.motion_deg, rot_rel=self.rot_rel, units=self.units)
            if self.trans_rel_best is not None:
                out["trans_rel_best"] = self.trans_rel_best
            out["cost"] = self.cost
        out["cost_any_units"] = self.cost_any_units
        if self.chosen is not None:
            out["class"] = "chosen" if self.chosen else "other"
        return out


@dataclass(frozen=True)
class UnitsCandidate:
    """One stage-2 reading of the two files' units under the chosen interpretation: `allowed` by
    the options, its relative translation figures and `cost`."""

    robot_units: str
    camera_units: str
    allowed: bool
    trans_rel: float
    board_trans_rel: float
    cost: float

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ConventionReport:
    """The interpretation kept, the paired poses under it, and the evidence.

    `T_base_tcp`, `T_cam_board` (m, 4, 4) metres in canonical direction; `candidates` every
    stage-1 `Candidate`, `units_candidates` every stage-2 `UnitsCandidate`; `warnings` loud (an
    explicit option is contradicted), `notes` informative (an assumption was overruled or
    confirmed by the data).
    """

    setup: Setup
    robot_inverted: bool
    camera_inverted: bool
    robot_rotation: str
    camera_rotation: str
    robot_units: str
    camera_units: str
    T_base_tcp: np.ndarray
    T_cam_board: np.ndarray
    candidates: list
    units_candidates: list
    margin_rotation: float
    margin_units: float
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    setup_source: str = "option"
    ties: list = field(default_factory=list)
    camera_direction_source: str = "option"

    @property
    def margin(self) -> float:
        """The smallest margin of any reading the data decided (1.0 for a tie taken by default)."""
        return min([self.margin_rotation, self.margin_units] +
                   [float(t.get("margin", 1.0)) for t in self.ties])

    def summary(self) -> dict:
        return {"setup": self.setup.value, "setup_source": self.setup_source,
                "robot": {"holds": "T_tcp_base" if self.robot_inverted else "T_base_tcp",
                          "rotation": self.robot_rotation, "units": self.robot_units},
                "camera": {"holds": "T_board_cam" if self.camera_inverted else "T_cam_board",
                           "rotation": self.camera_rotation, "units": self.camera_units},
                "margin_rotation": self.margin_rotation, "margin_units": self.margin_units,
                "margin": self.margin, "ties": [dict(t) for t in self.ties],
                "camera_direction_source": self.camera_direction_source,
                "candidates": [c.as_dict() for c in self.candidates],
                "units_candidates": [u.as_dict() for u in self.units_candidates],
                "warnings": list(self.warnings), "notes": list(self.notes)}

    def describe(self) -> str:
        """One line; with a tie the margin printed is the tie's (about 1x), never a wide one."""
        s = self.summary()
        if self.ties:
            margins = "; ".join(f"TIE ({_margin(t.get('margin', 1.0))}): {t['text']}"
                                for t in self.ties)
        else:
            margins = (f"runner-up costs {_margin(self.margin_rotation)} (interpretation), "
                       f"{_margin(self.margin_units)} (units)")
        return (f"conventions: {self.setup} ({self.setup_source}); robot file holds "
                f"{s['robot']['holds']} [{self.robot_rotation}, {self.robot_units}]; camera file "
                f"holds {s['camera']['holds']} [{self.camera_rotation}, {self.camera_units}] "
                f"(direction: {self.camera_direction_source}); {margins}")


def _margin(m: float) -> str:
    return "n/a (no alternative left open)" if not np.isfinite(m) else f"{m:.3g}x"


# ---------------------------------------------------------------------------------- scoring

def _pairs(n: int, rng, max_motions: int = MAX_MOTIONS) -> np.ndarray:
    """The scoring pairs: all of them up to `max_motions`, else the consecutive ones and random
    others (seeded), `max_motions` in all."""
    if n * (n - 1) // 2 <= max_motions:
        i, j = np.triu_indices(n, k=1)
        return np.stack([j, i], axis=1)
    cons = np.stack([np.arange(1, n), np.arange(n - 1)], axis=1)
    k = max(0, max_motions - len(cons))
    a = rng.integers(0, n, size=(k, 2))
    a = a[a[:, 0] != a[:, 1]]
    return np.concatenate([cons, a])


def _default_solver(A, B, method, axis_scatter=None):
    return solve_axxb(A, B, method=method, axis_scatter=axis_scatter).X


@dataclass(frozen=True)
class _RobotSide:
    """The robot side P of the candidates, computed once for every candidate that uses it
    (`of`): the motions A over the scoring pairs, their angles (rad) and which rotate enough to be
    used (`use`), and the parts of the translation figures that do not depend on the camera side
    (the least-squares t_X of (I - R_A) t = t_A - R t_B is linear in its right-hand side:
    t = t1 - t2 with t1 from t_A alone): `L_pinv` the pseudo-inverse of the stacked I - R_A,
    `a` the residual's robot part, `U` the board position's robot part (centred), `msq_tA` the
    mean square robot motion translation, `qA` the motions' rotations as quaternions."""

    P: np.ndarray
    use: np.ndarray
    A: np.ndarray
    ang: np.ndarray
    L_pinv: np.ndarray
    a: np.ndarray
    U: np.ndarray
    msq_tA: float
    axis_scatter: dict
    qA: np.ndarray

    @property
    def RA(self) -> np.ndarray:
        return self.A[:, :3, :3]

    @property
    def tA(self) -> np.ndarray:
        return self.A[:, :3, 3]

    @classmethod
    def of(cls, F, inverse: bool, pairs) -> "_RobotSide":
        P = se3.inv(F) if inverse else F
        A = robot_motions(P, pairs)
        ang = se3.rotation_angle_rad(A[:, :3, :3])
        # Motions that hardly rotate carry no rotation information and blur the figures.
        use = ang > 0.05 * np.median(ang)
        if use.sum() < 3:
            use = np.ones(len(A), bool)
        A, ang = A[use], ang[use]
        RA, tA = A[:, :3, :3], A[:, :3, 3]
        L = (np.eye(3)[None] - RA).reshape(-1, 3)
        # the pseudo-inverse with lstsq's default cut-off, so that L+ b is lstsq(L, b)
        L_pinv = np.linalg.pinv(L, rcond=np.finfo(float).eps * max(L.shape))
        t1 = L_pinv @ tA.reshape(-1)
        U = P[:, :3, :3] @ t1 + P[:, :3, 3]
        return cls(P, use, A, ang, L_pinv, tA + RA @ t1 - t1, U - U.mean(axis=0),
                   float(np.mean(np.sum(tA ** 2, 1))), rotation_axis_scatter(A),
                   se3.quat_xyzw_from_so3(RA))


def _camera_side(F, inverse: bool, pairs):
    """(C, its motions B over the scoring pairs, their rotations as quaternions)."""
    C = se3.inv(F) if inverse else F
    B = camera_motions(C, pairs)
    return C, B, se3.quat_xyzw_from_so3(B[:, :3, :3])


def _scores(robot: _RobotSide, cameras: list, solver, method, unit_factors,
            scale_free: bool = False) -> list:
    """Scale-free consistency figures of the interpretations of one robot side P with each camera
    side (C, B, B's rotations as quaternions) of `cameras`, one dict each (the figures of the
    ones X is found for computed together).

    Rotation: median AX=XB rotation residual and median spread of the board's world orientation,
    each divided by the median robot motion angle (radians read as degrees shrink every rotation,
    and with it every residual; the ratio does not).  Translation, for each (robot factor, camera
    factor) in `unit_factors`: the median AX=XB translation residual and the board's position
    spread, each divided by the geometric mean of the robot and camera motion translations, with
    t_X refitted by least squares for that scaling.  With `scale_free` (the camera translations
    known up to one factor) the camera factor is refitted with t_X.
    """
    figs, solved = [None] * len(cameras), []
    # The robot motions' axis figures once for every camera side (the default solver's check).
    kw = {"axis_scatter": robot.axis_scatter} if solver is _default_solver else {}
    for k, (C, B, _) in enumerate(cameras):
        try:
            solved.append((k, solver(robot.A, B[robot.use], method, **kw)))
        except HandEyeError as exc:
            figs[k] = {"error": str(exc)[:160], "cost": float("inf"), "units": {}, "_exc": exc}
    if not solved:
        return figs
    scale_rot = float(np.degrees(np.median(robot.ang)))
    if not scale_rot > 0:
        for k, _ in solved:
            figs[k] = {"error": "the robot does not rotate", "cost": float("inf"), "units": {}}
        return figs
    idx = [k for k, _ in solved]
    R = np.array([X[:3, :3] for _, X in solved])                          # (K, 3, 3)
    C = np.array([cameras[k][0] for k in idx])                            # (K, n, 4, 4)
    B = np.array([cameras[k][1][robot.use] for k in idx])                 # (K, m, 4, 4)
    qB = np.array([cameras[k][2][robot.use] for k in idx])                # (K, m, 4)
    PR, Rk = robot.P[None, :, :3, :3], R[:, None]
    rot = np.degrees(_residual_angles(robot.qA, qB, R))
    W = PR @ Rk @ C[..., :3, :3]
    Wm = se3.project_to_so3(W.sum(axis=1))
    brot = np.degrees(se3.rotation_angle_rad(np.swapaxes(Wm, -1, -2)[:, None] @ W))
    rot_med, brot_med = np.median(rot, axis=1), np.median(brot, axis=1)
    units = _unit_figures(robot, C, B[..., :3, 3], R, unit_factors, scale_free)
    for j, k in enumerate(idx):
        f = {"rot_deg": float(rot_med[j]), "board_rot_deg": float(brot_med[j]),
             "motion_deg": scale_rot}
        f["rot_rel"] = (f["rot_deg"] + f["board_rot_deg"]) / scale_rot
        f["units"] = units[j]
        figs[k] = f
    return figs


def _residual_angles(qA, qB, R):
    """(K, m) angles (rad) of the AX = XB rotation residuals R_A R_X R_B^T R_X^T of motions with
    unit quaternions qA (m, 4) and qB (K, m, 4) [qx, qy, qz, qw] under K rotations R (K, 3, 3) of
    X: the angle between R_X^T R_A R_X (qA's vector part turned by R_X^T) and R_B, 2 atan2(|v|,
    |w|) of their relative quaternion (exact near 0).  A quarter of the arithmetic of the three
    stacked matrix products it replaces, on each interpretation's 1500 motions."""
    vA = qA[:, :3] @ R                                      # (K, m, 3): R_X^T v_A
    qA_turned = np.concatenate([vA, np.broadcast_to(qA[:, 3:], vA.shape[:-1] + (1,))], axis=-1)
    return se3.relative_angle_quat_rad(qB, qA_turned)


def _unit_figures(robot: _RobotSide, C, tB0, R, unit_factors, scale_free: bool) -> list:
    """_scores' translation figures for every (robot factor fr, camera factor fc) at once, for K
    camera sides (C (K, n, 4, 4), their motions' translations tB0 (K, m, 3), X's rotations R
    (K, 3, 3)): one {units key: figures} per camera side.  The least-squares t_X of
    (I - R_A) t = fr t_A - fc R t_B is linear in the factors, so it is fr t1 - fc t2, and so are
    the residuals (fr a - fc b) and the board's positions (fr U + fc V); the robot parts t1, a, U
    are the robot side's."""
    keys = list(unit_factors)
    K = len(R)
    fr = np.array([unit_factors[k][0] for k in keys], float)
    fc = np.tile(np.array([unit_factors[k][1] for k in keys], float), (K, 1))     # (K, u)
    RA, P = robot.RA, robot.P
    if scale_free:
        fc *= np.array([[_free_scale(RA, robot.tA * a, tB0[j] * b, R[j]) for a, b in
                         zip(fr, fc[j])] for j in range(K)])
    tBR = tB0 @ np.swapaxes(R, -1, -2)                                    # (K, m, 3)
    t2 = (robot.L_pinv @ tBR.reshape(K, -1).T).T                          # (K, 3)
    b = tBR + np.einsum("mij,kj->kmi", RA, t2) - t2[:, None]
    res = np.linalg.norm(fr[None, :, None, None] * robot.a - fc[:, :, None, None] * b[:, None],
                         axis=-1)                                         # (K, u, m)
    V = np.einsum("nij,knj->kni", P[:, :3, :3], C[..., :3, 3] @ np.swapaxes(R, -1, -2)
                  - t2[:, None])
    V = V - V.mean(axis=1, keepdims=True)
    bt = np.linalg.norm(fr[None, :, None, None] * robot.U + fc[:, :, None, None] * V[:, None],
                        axis=-1)                                          # (K, u, n)
    msq_tB = np.mean(np.sum(tB0 ** 2, -1), axis=1)                        # (K,)
    sc = np.sqrt(np.sqrt(fr[None] ** 2 * robot.msq_tA) * np.sqrt(fc ** 2 * msq_tB[:, None]))
    ok = np.isfinite(sc) & (sc > 0)
    u = len(keys)
    m_res = np.median(res.reshape(K * u, -1), axis=1).reshape(K, u)
    m_bt = np.median(bt.reshape(K * u, -1), axis=1).reshape(K, u)
    out = []
    for j in range(K):
        units = {}
        for k, key in enumerate(keys):
            if not ok[j, k]:
                units[key] = {"trans_rel": float("inf"), "board_trans_rel": float("inf"),
                              "cost": float("inf")}
                continue
            f = {"trans_rel": float(m_res[j, k] / sc[j, k]),
                 "board_trans_rel": float(m_bt[j, k] / sc[j, k])}
            f["cost"] = f["trans_rel"] + f["board_trans_rel"]
            units[key] = f
        out.append(units)
    return out


def _free_scale(RA, tA, tB, R) -> float:
    """The factor s of (I - R_A) t_X + s R t_B = t_A by least squares (1 where it is not
    positive: this reading does not fit)."""
    L = np.concatenate([(np.eye(3)[None] - RA), (tB @ R.T)[:, :, None]], axis=2).reshape(-1, 4)
    x = np.linalg.lstsq(L, tA.reshape(-1), rcond=None)[0]
    return float(x[3]) if np.isfinite(x[3]) and x[3] > 0 else 1.0


def _scale(T, factor):
    T = np.array(T, dtype=float, copy=True)
    T[..., :3, 3] *= factor
    return T


# -------------------------------------------------------------------------------- pure core

@dataclass(frozen=True)
class _Options:
    """What the caller of `check_conventions` fixed (not None) or suggested, for its steps: the
    fixed dimensions (None = free), what cheirality and the column names suggest (`*_prior`, or
    None), the units as read and the unit candidates (one entry = fixed), the magnitude guesses
    (`units_prior`), the decision ratios."""

    setup: Setup | None
    robot_inverted: bool | None
    camera_inverted: bool | None
    robot_rotation: str | None
    camera_rotation: str | None
    camera_inverted_prior: bool | None
    robot_rotation_prior: str | None
    camera_rotation_prior: str | None
    robot_units_read: str
    camera_units_read: str
    robot_units: tuple
    camera_units: tuple
    units_prior: dict
    ambiguity_ratio: float = AMBIGUITY_RATIO
    contradiction_ratio: float = CONTRADICTION_RATIO
    camera_scale_free: bool = False

    @property
    def eye_to_hand(self) -> bool | None:
        return None if self.setup is None else (self.setup == Setup.EYE_TO_HAND)

    @property
    def want_camera_inverted(self) -> bool:
        if self.camera_inverted is not None:
            return self.camera_inverted
        return bool(self.camera_inverted_prior)

    def allowed(self, r) -> bool:
        """Does stage-1 row `r` agree with every dimension the caller fixed?"""
        if self.robot_rotation is not None and r.robot_rotation != self.robot_rotation:
            return False
        if self.camera_rotation is not None and r.camera_rotation != self.camera_rotation:
            return False
        if self.camera_inverted is not None and r.camera_inverted != self.camera_inverted:
            return False
        if self.eye_to_hand is not None and self.robot_inverted is not None:
            if r.robot_side_inverse != (self.robot_inverted != self.eye_to_hand):
                return False
        return True

    def units_allowed(self, key: str) -> bool:
        """Is the "robot/camera" units key (e.g. "mm/m") among the candidates?"""
        ru, cu = key.split("/")
        return ru in self.robot_units and cu in self.camera_units

    def is_prior(self, r) -> bool:
        """Does row `r` use the rotation forms the column names suggest (where they suggest one)?"""
        robot_ok = (self.robot_rotation_prior is None
                    or r.robot_rotation == self.robot_rotation_prior)
        camera_ok = (self.camera_rotation_prior is None
                     or r.camera_rotation == self.camera_rotation_prior)
        return robot_ok and camera_ok

    def close_call(self, rival_cost: float, best_cost: float) -> bool:
        """Is a rival within the ambiguity margin of the best?"""
        return rival_cost < self.ambiguity_ratio * best_cost + REL_FLOOR


def check_conventions(robot_forms: dict, camera_forms: dict, *, setup: Setup | str | None = None,
                      robot_inverted: bool | None = None, camera_inverted: bool | None = None,
                      robot_rotation: str | None = None, camera_rotation: str | None = None,
                      camera_inverted_prior: bool | None = None, robot_rotation_prior: str | None = None,
                      camera_rotation_prior: str | None = None, robot_units_read: str = "m",
                      camera_units_read: str = "m",
                      robot_units: list | None = None, camera_units: list | None = None,
                      units_prior: dict | None = None, explicit: dict | None = None,
                      method: str = "kronecker-2step", solver=None, seed: int = 0,
                      ambiguity_ratio: float = AMBIGUITY_RATIO,
                      contradiction_ratio: float = CONTRADICTION_RATIO,
                      camera_scale_free: bool = False,
                      cheirality: bool = False,
                      max_motions: int = MAX_MOTIONS) -> ConventionReport:
    """Score the interpretations and keep the consistent one.

    `robot_forms` / `camera_forms`: {rotation form: (m, 4, 4) paired poses in the *file's* direction,
    metres as read with `*_units_read`}; the first key is the reader's own choice.  `setup`,
    `*_inverted`, `*_rotation` fix a dimension when not None (the user or the format said so);
    `robot_inverted=None` means the default (False) unless the data and a given setup say otherwise.
    `camera_inverted_prior` picks between the two members of a class the data cannot tell apart
    (see the module docstring) when `camera_inverted` is None: decisive cheirality (the board in
    front); None where there is none, and then the default T_cam_board is taken and the tie is
    reported (`ties`, a margin of 1x).
    `*_rotation_prior` (the form the column names suggest) settles near-ties of rotation forms.
    `robot_units` / `camera_units` are the unit candidates (a single entry = fixed); `units_prior`
    {"robot": "mm", "camera": "m"} the magnitude guesses used to fix the absolute scale.
    `explicit` names the dimensions the user stated by option ({"setup", "robot_inverted", ...}:
    contradicting them warns instead of silently overruling).  `solver(A, B, method) -> X`.
    `camera_scale_free`: the camera translations are known up to one factor (refitted per
    candidate; the units then cannot be told from the data and stay as read).
    `max_motions`: the candidates are scored on at most this many motions (all pairs of rows
    below it; else the consecutive ones and seeded random others).
    `cheirality`: `camera_inverted_prior` comes from the camera rows themselves
    (`camera_direction_prior` on the rows the cheapest reading's chain fits: gross outliers are no
    observations of the board), with a note saying why, unless `camera_inverted` is explicit.
    Long because its stages share the options, notes and ties it fills in order; each stage's
    work is in its own function.
    """
    solver = solver or _default_solver
    explicit = set(explicit or ())
    opts = _Options(
        setup=None if setup is None else Setup.parse(setup), robot_inverted=robot_inverted,
        camera_inverted=camera_inverted, robot_rotation=robot_rotation,
        camera_rotation=camera_rotation, camera_inverted_prior=camera_inverted_prior,
        robot_rotation_prior=robot_rotation_prior, camera_rotation_prior=camera_rotation_prior,
        robot_units_read=robot_units_read, camera_units_read=camera_units_read,
        robot_units=tuple(robot_units or [robot_units_read]),
        camera_units=tuple(camera_units or [camera_units_read]),
        units_prior=dict(units_prior or {}), ambiguity_ratio=ambiguity_ratio,
        contradiction_ratio=contradiction_ratio, camera_scale_free=camera_scale_free)
    rng = np.random.default_rng(seed)
    n = len(robot_forms[next(iter(robot_forms))])
    if n < 3:
        raise InputError(f"the convention check needs at least 3 pose pairs, got {n}")
    pairs = _pairs(n, rng, max_motions)
    warnings, notes, ties = [], [], []

    # stage 1: rotation forms and directions; then what they mean for the setup
    rows, errors = _candidate_rows(robot_forms, camera_forms, pairs, solver, method, opts)
    ok = _solvable(rows, errors, opts)
    if cheirality and "camera_inverted" not in explicit:
        # a prior only: it picks between readings that fit exactly alike, never against the data
        prior, why = _chain_cheirality(min(ok, key=lambda r: r.cost), robot_forms, camera_forms,
                                       pairs, solver, method)
        opts = replace(opts, camera_inverted_prior=prior)
        notes.append(f"camera direction: {why}")
    best, margin = _choose_interpretation(rows, ok, robot_forms, camera_forms, opts, warnings,
                                          notes, ties)
    rows = mark_chosen(rows, best)
    c_source = _direction_tie(best, ok, opts, explicit, warnings, ties)
    final_setup, r_inv, setup_source = _resolve_setup(best, opts, notes)
    _reading_notes(best, robot_forms, camera_forms, opts, notes)
    # stage 2: units, from the chosen interpretation's figures
    bu, urows, margin_u = _choose_units(best, opts, warnings, notes)

    c_inv = best.camera_inverted
    Fs = _scale(robot_forms[best.robot_rotation],
                UNITS[bu.robot_units] / UNITS[robot_units_read])
    Cs = _scale(camera_forms[best.camera_rotation],
                UNITS[bu.camera_units] / UNITS[camera_units_read])
    T_base_tcp = se3.inv(Fs) if r_inv else Fs
    T_cam_board = se3.inv(Cs) if c_inv else Cs
    return ConventionReport(final_setup, bool(r_inv), bool(c_inv), best.robot_rotation,
                            best.camera_rotation, bu.robot_units, bu.camera_units,
                            T_base_tcp, T_cam_board, rows, urows, margin, margin_u, warnings, notes,
                            setup_source, ties, c_source)


# Rows whose board world pose departs from the others' by more than this many times their median
# departure (rotation and translation each) are no observations of the board for cheirality.
CHAIN_OUTLIER_FACTOR = 3.0


def _chain_cheirality(row: Candidate, robot_forms, camera_forms, pairs, solver, method):
    """`camera_direction_prior` of the camera rows (file direction, `row`'s rotation form) that
    the chain of `row`'s reading fits: P X C of each row against the others' (all rows where
    fewer than half fit, or X is not found).  Inverting both files leaves every row's fit as it
    is, so either member of the class gives the same rows."""
    F = camera_forms[row.camera_rotation]
    keep = np.ones(len(F), bool)
    try:
        robot = _RobotSide.of(robot_forms[row.robot_rotation], row.robot_side_inverse, pairs)
        C, B, _ = _camera_side(F, row.camera_inverted, pairs)
        X = solver(robot.A, B[robot.use], method)
        W = robot.P @ X @ C
        Wm = se3.project_to_so3(W[:, :3, :3].sum(axis=0))
        rot = se3.rotation_angle_rad(Wm.T[None] @ W[:, :3, :3])
        t = W[:, :3, 3]
        dist = np.linalg.norm(t - np.median(t, axis=0), axis=1)
        # floors: on noise-free rows the medians are rounding, and every row fits
        fit = (rot <= CHAIN_OUTLIER_FACTOR * np.median(rot) + 1e-3) & \
            (dist <= CHAIN_OUTLIER_FACTOR * np.median(dist)
             + 1e-3 * float(np.median(np.linalg.norm(t, axis=1))))
        if fit.sum() >= len(F) / 2:
            keep = fit
    except (HandEyeError, np.linalg.LinAlgError):
        pass
    prior, why = camera_direction_prior(F[keep])
    if not keep.all():
        why += f" (over the {int(keep.sum())} of {len(F)} rows the chain fits)"
    return prior, why


# ------------------------------------------------------------- stage 1: forms and directions

def _unit_combos(opts: _Options) -> dict:
    """{"robot/camera" units, e.g. "mm/m": (robot factor, camera factor) from the units read}."""
    return {f"{ru}/{cu}": (UNITS[ru] / UNITS[opts.robot_units_read],
                           UNITS[cu] / UNITS[opts.camera_units_read])
            for ru in ("m", "mm") for cu in ("m", "mm")}


def _candidate_rows(robot_forms, camera_forms, pairs, solver, method, opts: _Options):
    """(one scored Candidate per (robot form, camera form, robot-side direction, camera
    direction), the solver errors met)."""
    combos = _unit_combos(opts)
    # Each side's poses and motions are shared by the candidates that use them.
    robot = {(rf, e): _RobotSide.of(F, e, pairs) for rf, F in robot_forms.items()
             for e in (False, True)}
    camera = {(cf, e): _camera_side(F, e, pairs) for cf, F in camera_forms.items()
              for e in (False, True)}
    figs = {}
    for key, side in robot.items():
        for ck, fig in zip(camera, _scores(side, list(camera.values()), solver, method, combos,
                                           opts.camera_scale_free)):
            figs[key, ck] = fig
    keys = [((rf, e_r), (cf, c_inv)) for rf, cf, e_r, c_inv in
            itertools.product(robot_forms, camera_forms, [False, True], [False, True])]
    rows = [_candidate_row(rk[0], ck[0], rk[1], ck[1], figs[rk, ck], opts) for rk, ck in keys]
    # The errors in the rows' order: the first one met is the one a refusal reports.
    return rows, [figs[k]["_exc"] for k in keys if "_exc" in figs[k]]


def _candidate_row(rf, cf, e_r, c_inv, fig, opts: _Options) -> Candidate:
    """The Candidate of one interpretation: its figures, `cost` (allowed units) and
    `cost_any_units`."""
    if "rot_rel" not in fig:
        return Candidate(rf, cf, e_r, c_inv, units=fig["units"], error=fig["error"])
    # Rotation and translation together: a mis-ordered quaternion is a constant times the
    # inverse rotation, which rotation residuals alone cannot tell from an inverted pose.
    allowed_u = [v["cost"] for k, v in fig["units"].items()
                 if opts.units_allowed(k) and np.isfinite(v["cost"])]
    any_u = [v["cost"] for v in fig["units"].values() if np.isfinite(v["cost"])]
    best_u = float(min(allowed_u)) if allowed_u else None
    return Candidate(
        rf, cf, e_r, c_inv, cost=_INF if best_u is None else fig["rot_rel"] + best_u,
        # the same with any units: what the data would say if the units were free
        cost_any_units=fig["rot_rel"] + float(min(any_u)) if any_u else _INF,
        units=fig["units"], rot_deg=fig["rot_deg"], board_rot_deg=fig["board_rot_deg"],
        motion_deg=fig["motion_deg"], rot_rel=fig["rot_rel"], trans_rel_best=best_u)


def _solvable(rows, errors, opts: _Options) -> list:
    """The allowed rows with a finite cost; the solver's SolveError (degenerate motion under every
    interpretation, exit 3) or an InputError when there is none."""
    ok = [r for r in rows if opts.allowed(r) and np.isfinite(r.cost)]
    if not ok:
        solve_errs = [e for e in errors if isinstance(e, SolveError)]
        if solve_errs:
            # Degenerate motion under every interpretation: the data cannot decide (exit 3).
            raise solve_errs[0]
        errs = "; ".join(sorted({r.error or "?" for r in rows}))
        raise InputError(f"no interpretation of the pose files could be solved ({errs})")
    return ok


def _member(members, opts: _Options) -> Candidate:
    """The member of a class the camera prior picks (cheapest among equals)."""
    return min(members, key=lambda r: (r.camera_inverted != opts.want_camera_inverted,
                                       r.cost))


def _choose_interpretation(rows, ok, robot_forms, camera_forms, opts: _Options, warnings,
                           notes, ties):
    """Stage 1's pick among the solvable rows `ok` and its margin over the runner-up class.

    Warns when the options are contradicted; settles a near-tie of rotation forms by the column
    names, and a near-tie of directions by the default directions (a tie, in `ties`); refuses
    (InputError) what stays a tie.  The margin is the cheapest other class over the chosen one
    (below 1 where a default or the column names kept a reading that fits slightly worse).
    """
    # P X C = W  <=>  inv(P) W inv(C) = X: inverting both sides only swaps X with the board's world
    # pose, so the data see classes {(P, C), (inv P, inv C)}; the camera prior picks the member.
    classes = {}
    for r in ok:
        classes.setdefault(_class_key(r), []).append(r)
    ranked = sorted(classes.values(), key=lambda m: min(r.cost for r in m))
    best = _member(ranked[0], opts)
    best_cost = min(r.cost for r in ranked[0])
    overall = min(rows, key=lambda r: r.cost_any_units)
    rivals = [min(m, key=lambda r: r.cost) for m in ranked[1:]]
    contradicted = overall.cost_any_units * opts.contradiction_ratio + REL_FLOOR < best_cost
    if contradicted:
        best, best_cost = _obey_contradicted_options(ok, best, best_cost, overall, robot_forms,
                                                     camera_forms, opts, warnings)
        rivals = []
    if rivals and opts.close_call(rivals[0].cost, best_cost):
        best, best_cost, rivals = _settle_by_column_names(best, best_cost, rivals, classes, opts,
                                                          notes)
    if rivals and opts.close_call(rivals[0].cost, best_cost):
        best, best_cost, rivals = _settle_by_default_directions(best, best_cost, rivals, classes,
                                                                opts, ties)
    if rivals and opts.close_call(rivals[0].cost, best_cost):
        raise InputError(
            "the pose files are ambiguous: two interpretations fit about equally ("
            + _fmt_row(best) + " vs " + _fmt_row(rivals[0]) + "); state the convention with "
            "--setup, --inverted/--camera-inverted, --rotation/--camera-rotation")
    others = [min(r.cost for r in m) for k, m in classes.items() if k != _class_key(best)]
    chosen_cost = min(r.cost for r in classes.get(_class_key(best), [best]))
    margin = float(min(others) / max(chosen_cost, 1e-12)) if others and not contradicted \
        else float("inf")
    return best, margin


def mark_chosen(rows, best) -> list:
    """The rows, each marked whether it is in the class of `best` (the class the check kept)."""
    return [replace(r, chosen=_class_key(r) == _class_key(best)) for r in rows]


def _default_directions(r, opts: _Options) -> bool:
    """Does row `r` read both files in the default (or stated) directions under the given setup:
    the robot file T_base_tcp, the camera file T_cam_board?  None when no setup is given (every
    class then holds such a row, under one setup or the other)."""
    if opts.eye_to_hand is None:
        return None
    want_r = bool(opts.robot_inverted) if opts.robot_inverted is not None else False
    want_c = bool(opts.camera_inverted) if opts.camera_inverted is not None else False
    return (r.robot_side_inverse != opts.eye_to_hand) == want_r and \
        r.camera_inverted == want_c


def _settle_by_default_directions(best, best_cost, rivals, classes, opts: _Options, ties):
    """A near-tie of two classes that differ only in direction (same rotation forms) under a
    given setup: the class holding the default directions is kept and the tie recorded with its
    honest margin.  -> (best, best cost, rivals left open)."""
    rv = rivals[0]
    if (rv.robot_rotation, rv.camera_rotation) != (best.robot_rotation,
                                                         best.camera_rotation):
        return best, best_cost, rivals
    pick = None
    for key in (_class_key(best), _class_key(rv)):
        members = [r for r in classes[key] if _default_directions(r, opts)]
        if members and pick is None:
            pick = (key, members[0])
    if pick is None:
        return best, best_cost, rivals
    key, row = pick
    cost = min(r.cost for r in classes[key])
    other = min(r.cost for k, m in classes.items() if k != key for r in m)
    ties.append({"what": "directions", "margin": float(other / max(cost, 1e-12)),
                 "text": "two readings of the file directions fit about equally ("
                         + _fmt_row(row) + " vs the runner-up at "
                         f"{other / max(cost, 1e-12):.2f}x); the default directions (robot "
                         "T_base_tcp, camera T_cam_board) are kept"})
    return row, cost, []


def _direction_tie(best, ok, opts: _Options, explicit: set, warnings, ties) -> str:
    """Where the camera direction of the chosen class came from: the options or the format
    (only one member allowed), decisive cheirality, or the default T_cam_board -- a tie the
    data cannot decide (inverting both files fits exactly as well), recorded in `ties`."""
    members = [r for r in ok if _class_key(r) == _class_key(best)]
    if len({r.camera_inverted for r in members}) < 2:
        prior = opts.camera_inverted_prior
        if prior is not None and best.camera_inverted != prior and \
                "camera_inverted" not in explicit:
            warnings.append("WARNING: the stated options are contradicted by the data: they make "
                            "the camera poses fit only as "
                            + ("T_board_cam" if best.camera_inverted else "T_cam_board")
                            + ", where cheirality says the opposite; best allowed "
                            + _fmt_row(best))
        if "camera_inverted" in explicit:
            return "option"
        if {"setup", "inverted"} <= explicit:
            return "option (setup and robot direction)"
        return "format" if opts.camera_inverted is not None else "option"
    if opts.camera_inverted_prior is not None:
        return "cheirality (the two readings fit exactly alike)"
    other = [r for r in members if r.camera_inverted != best.camera_inverted][0]
    ties.append({"what": "camera direction", "margin": 1.0,
                 "text": "reading both pose files inverted fits exactly as well ("
                         + ("P=inv(robot file)" if other.robot_side_inverse else "P=robot file")
                         + ", camera file T_board_cam); cheirality does not tell the two apart "
                         "(the board in view in both readings, or in neither: a trajectory whose "
                         "origin is not the board, or the target out of view in most rows), so "
                         "the default camera T_cam_board is taken"
                         + ("" if opts.eye_to_hand is not None else
                            "; with the setup not stated, the other reading is the other setup "
                            "(rerun with --setup to decide)")})
    return "default (tie)"


def _obey_contradicted_options(ok, best, best_cost, overall, robot_forms, camera_forms,
                               opts: _Options, warnings):
    """Every interpretation the options allow is bad, so ties among them mean nothing: keep the
    reader's own forms where allowed, obey the options, and say so loudly.  -> (best, its cost)."""
    warnings.append("WARNING: the stated options are contradicted by the data: best allowed "
                    + _fmt_row(best) + ", but " + _fmt_row(overall) + " with units "
                    + _best_units(overall) + " fits "
                    f"{best_cost / max(overall.cost_any_units, 1e-12):.1f}x better")
    rf0, cf0 = next(iter(robot_forms)), next(iter(camera_forms))
    pick = [r for r in ok if r.robot_rotation == rf0 and r.camera_rotation == cf0]
    if pick:
        best = _member(pick, opts)
        best_cost = best.cost
    return best, best_cost


def _settle_by_column_names(best, best_cost, rivals, classes, opts: _Options, notes):
    """A near-tie of rotation forms (same direction class) that the column names settle: the
    form they suggest is kept, with a note.  -> (best, best cost, rivals left open)."""
    rv = rivals[0]
    same_dir = _class_key(rv)[2] == _class_key(best)[2]
    if same_dir and opts.is_prior(best) and not opts.is_prior(rv):
        notes.append("rotation form kept from the column names: the data barely tell it from "
                     + _fmt_row(rv))
        return best, best_cost, []
    if same_dir and opts.is_prior(rv) and not opts.is_prior(best):
        notes.append("rotation form kept from the column names: " + _fmt_row(best) +
                     " fits only slightly better")
        members = classes[_class_key(rv)]
        return _member(members, opts), min(r.cost for r in members), []
    return best, best_cost, rivals


def _resolve_setup(best, opts: _Options, notes):
    """(setup, robot file inverted?, where the setup came from) for the chosen row: the data fix
    only whether P is the robot file or its inverse; the stated setup, or else the default robot
    direction (T_base_tcp), fixes the rest."""
    e_r = best.robot_side_inverse
    eth_given = opts.eye_to_hand
    if eth_given is not None:
        r_inv = e_r != eth_given
        if opts.robot_inverted is None and r_inv:
            other = Setup.EYE_IN_HAND if eth_given else Setup.EYE_TO_HAND
            notes.append(f"the robot poses fit {opts.setup} only as T_tcp_base (inverted); reading "
                         f"them inverted. The data cannot tell this from a {other} setup with "
                         "T_base_tcp poses: the numbers of X are the same, only its meaning "
                         "differs")
        return opts.setup, r_inv, "option"
    r_inv = bool(opts.robot_inverted) if opts.robot_inverted is not None else False
    final_setup = Setup.EYE_TO_HAND if (e_r != r_inv) else Setup.EYE_IN_HAND
    holds = "T_tcp_base" if r_inv else "T_base_tcp"
    notes.append(f"setup {final_setup} inferred from the data, assuming the robot file holds "
                 f"{holds}")
    return final_setup, r_inv, f"data (given the robot file holds {holds})"


def _reading_notes(best, robot_forms, camera_forms, opts: _Options, notes):
    """Notes for each free reading the data changed: camera direction, rotation forms."""
    if opts.camera_inverted is None and best.camera_inverted:
        notes.append("the camera poses fit only as T_board_cam (inverted); reading them inverted")
    rf0 = next(iter(robot_forms))
    if opts.robot_rotation is None and best.robot_rotation != rf0:
        notes.append(f"robot rotation read as {best.robot_rotation} (not {rf0}): it fits better")
    cf0 = next(iter(camera_forms))
    if opts.camera_rotation is None and best.camera_rotation != cf0:
        notes.append(f"camera rotation read as {best.camera_rotation} (not {cf0}): it fits "
                     "better")


# ------------------------------------------------------------------------------ stage 2: units

def _choose_units(best, opts: _Options, warnings, notes):
    """Stage 2 on the chosen row's unit figures: (chosen unit row, every unit row, margin).

    The data fix only the ratio of the two files' units; among equal ratios the magnitude guesses
    decide.  Refuses (InputError) a near-tie of ratios; warns when the allowed units are
    contradicted."""
    urows = [UnitsCandidate(*k.split("/"), opts.units_allowed(k), v["trans_rel"],
                            v["board_trans_rel"], v["cost"]) for k, v in best.units.items()]
    ok_u = sorted([r for r in urows if r.allowed and np.isfinite(r.cost)],
                  key=lambda r: r.cost)
    if not ok_u:
        raise InputError("no unit interpretation of the pose files could be solved")
    bu = ok_u[0]
    # (m, m) and (mm, mm) score the same: among equal ratios the magnitudes decide.
    same_ratio = [r for r in ok_u if _ratio(r) == _ratio(bu)]
    bu = max(same_ratio, key=lambda r: (_units_prior_score(r, opts), -r.cost))
    other = [r for r in ok_u if _ratio(r) != _ratio(bu)]
    # Evidence for the units: the best other unit ratio, stated or not, against the chosen one.
    other_any = sorted([r for r in urows if _ratio(r) != _ratio(bu) and np.isfinite(r.cost)],
                       key=lambda r: r.cost)
    margin_u = float(other_any[0].cost / max(bu.cost, 1e-12)) if other_any else float("inf")
    if other and opts.close_call(other[0].cost, bu.cost):
        raise InputError("the units of the pose files are ambiguous: robot "
                         f"{bu.robot_units} / camera {bu.camera_units} (cost "
                         f"{bu.cost:.4g}) fits about as well as robot {other[0].robot_units} "
                         f"/ camera {other[0].camera_units} (cost {other[0].cost:.4g}); "
                         "state --units and --camera-units")
    _units_warnings_and_notes(bu, urows, opts, warnings, notes)
    return bu, urows, margin_u


def _units_prior_score(r, opts: _Options) -> int:
    """How many of the two files' units in row `r` match their magnitude guess (or as read)."""
    prior = opts.units_prior
    return (r.robot_units == prior.get("robot", opts.robot_units_read)) + \
           (r.camera_units == prior.get("camera", opts.camera_units_read))


def _units_warnings_and_notes(bu, urows, opts: _Options, warnings, notes):
    """Warn when free units would fit far better than the chosen ones; note overruled guesses."""
    best_any = min((r for r in urows if np.isfinite(r.cost)), key=lambda r: r.cost)
    if _ratio(best_any) != _ratio(bu) and \
            best_any.cost * opts.contradiction_ratio + REL_FLOOR < bu.cost:
        warnings.append("WARNING: the units given contradict the data: robot "
                        f"{bu.robot_units} / camera {bu.camera_units} leaves a relative "
                        f"translation residual of {bu.cost:.3g}, robot {best_any.robot_units} / camera "
                        f"{best_any.camera_units} only {best_any.cost:.3g}")
    prior = opts.units_prior
    for side, units in (("robot", bu.robot_units), ("camera", bu.camera_units)):
        if side in prior and units != prior[side]:
            notes.append(f"{side} units read as {units}, not the {prior[side]} their magnitudes "
                         "suggest: only that fits the other file")


# ------------------------------------------------------------------------------- row helpers

def _best_units(r):
    k = min(r.units, key=lambda k: r.units[k]["cost"]).split("/")
    return f"robot {k[0]} / camera {k[1]}"


def _ratio(r):
    return round(np.log10(UNITS[r.robot_units] / UNITS[r.camera_units]))


def _class_key(r):
    return (r.robot_rotation, r.camera_rotation, r.robot_side_inverse != r.camera_inverted)


def _fmt_row(r):
    side = "P=inv(robot file)" if r.robot_side_inverse else "P=robot file"
    cam = "camera inverted" if r.camera_inverted else "camera as T_cam_board"
    trans = float("nan") if r.trans_rel_best is None else r.trans_rel_best
    figs = (f"AX=XB rotation {r.rot_deg:.3g} deg, board spread {r.board_rot_deg:.3g} deg "
            f"over motions of {r.motion_deg:.3g} deg, relative translation residual "
            f"{trans:.3g}, cost {r.cost:.3g}" if r.rot_deg is not None else r.error or "failed")
    return f"[{side}, {cam}, robot {r.robot_rotation}, camera {r.camera_rotation}: {figs}]"


# -------------------------------------------------------------------------------------- shell

def _file_direction(series: PoseSeries) -> np.ndarray:
    poses = getattr(series, series.name)
    return se3.inv(poses) if series.form.inverted else poses


def _forms(series: PoseSeries, alternatives: list):
    """{rotation form: T in the file's direction (all rows)}: the form read first, then the
    alternatives re-read from the file (those that parse)."""
    first = series.form.rotation
    out = {first: _file_direction(series)}
    rest = [c for c in dict.fromkeys(alternatives) if c not in out]
    if not rest:
        return out
    read = read_rotation_forms(series.source, series.kind, rest,
                               units=series.form.units,
                               time_column=series.form.time_field
                               if series.form.format.endswith("csv") else None)
    for cand in rest:
        if cand in read and len(read[cand]) == len(series):
            out[cand] = read[cand]
    return out


def check_series(robot: PoseSeries, camera: PoseSeries, pairing, *, setup: Setup | None = None,
                 explicit: dict | None = None, method: str = "kronecker-2step", solver=None,
                 seed: int = 0, camera_scale_free: bool = False,
                 max_motions: int = MAX_MOTIONS) -> ConventionReport:
    """The check on two read files and their pairing (pipeline.associate.pairing.Pairing).

    `explicit`: the options the user stated, e.g. {"units": "mm", "rotation": None, "inverted":
    None, "camera_units": ..., "camera_rotation": ..., "camera_inverted": ..., "setup": ...}; None
    values are free.  What the format fixes (form.*_source == "format") is fixed too.
    """
    ex = {k: v for k, v in (explicit or {}).items() if v is not None}
    if setup is not None:
        ex.setdefault("setup", setup)
    rf = _forms(robot, _rotation_alternatives(robot, "rotation", ex))
    cf = _forms(camera, _rotation_alternatives(camera, "camera_rotation", ex))
    rf = {k: pairing.robot_poses(v, robot.t_s) for k, v in rf.items()}
    cf = {k: v[pairing.camera_index] for k, v in cf.items()}
    r_inv, c_inv = _fixed_directions(robot, camera, ex)
    rep = check_conventions(
        rf, cf, setup=ex.get("setup"), robot_inverted=r_inv, camera_inverted=c_inv,
        robot_rotation=_fixed_rotation(robot, "rotation", ex),
        camera_rotation=_fixed_rotation(camera, "camera_rotation", ex),
        robot_rotation_prior=_column_rotation(robot),
        camera_rotation_prior=_column_rotation(camera),
        cheirality=True, robot_units_read=robot.form.units,
        camera_units_read=camera.form.units,
        robot_units=[robot.form.units] if camera_scale_free else
        _unit_candidates(robot, "units", ex),
        camera_units=[camera.form.units] if camera_scale_free else
        _unit_candidates(camera, "camera_units", ex),
        units_prior=_units_guesses(robot, camera), explicit={k for k in ex}, method=method,
        solver=solver, seed=seed, camera_scale_free=camera_scale_free, max_motions=max_motions)
    return rep


# Rotation sources that leave the form open to the data (the reader assumed it, or read it off
# the column names) unless the user stated it.
_OPEN_ROTATION_SOURCES = ("assumed", "columns")


def _rotation_alternatives(series: PoseSeries, opt: str, ex: dict) -> list:
    """The rotation forms to re-read the file under, besides the one read first."""
    src = series.form.rotation_source
    if src in _OPEN_ROTATION_SOURCES and opt not in ex:
        return list(series.form.rotation_candidates)
    if src == "option" or opt in ex:
        # evaluated only to warn when the stated form is contradicted
        return list(series.form.rotation_alternatives)
    return []


def _fixed_rotation(series: PoseSeries, opt: str, ex: dict) -> str | None:
    """The rotation form the options or the format fix, None where the data may choose."""
    src = series.form.rotation_source
    return None if (src in _OPEN_ROTATION_SOURCES and opt not in ex) else series.form.rotation


def _column_rotation(series: PoseSeries) -> str | None:
    """The rotation form the column names suggest (settles near-ties), else None."""
    return series.form.rotation if series.form.rotation_source == "columns" else None


def _unit_candidates(series: PoseSeries, opt: str, ex: dict) -> list:
    """The units the data may choose among for one file."""
    # A clear magnitude guess is physics (a board 0.4 mm from the camera is no pose), so only
    # weak guesses leave both units open.
    if opt in ex or series.form.units_source == "format" or \
            series.form.units_guess_strength == "clear":
        return [series.form.units]
    return ["m", "mm"]


def _units_guesses(robot: PoseSeries, camera: PoseSeries) -> dict:
    """{"robot": ..., "camera": ...} the magnitude guesses of the files whose units were guessed."""
    prior = {}
    if robot.form.units_source.startswith("guess"):
        prior["robot"] = robot.form.units_guess
    if camera.form.units_source.startswith("guess"):
        prior["camera"] = camera.form.units_guess
    return prior


def _fixed_directions(robot: PoseSeries, camera: PoseSeries, ex: dict):
    """(robot inverted, camera inverted): each direction fixed by the options or the format (else
    None)."""
    r_inv = ex.get("inverted")
    if r_inv is None and robot.form.inverted_source == "format":
        r_inv = robot.form.inverted
    c_inv = ex.get("camera_inverted")
    if c_inv is None and camera.form.inverted_source == "format":
        c_inv = camera.form.inverted
    return r_inv, c_inv


# Cheirality is decisive only when nearly every sample has the board in view in one reading and
# at most half of them the board in front in the other ("nearly": gross outlier poses put a few
# boards behind, 6 % of the samples with 40 % of them outliers).  In view: in front, within
# VIEW_HALF_ANGLE_DEG of the optical axis (the board's origin is a corner of a board the camera
# sees whole: 45 deg off the axis at most with a 90 deg diagonal field), and seen at most
# VIEW_INCIDENCE_MAX_DEG from its normal, front or back (a detector finds no board seen edge-on).
# Rows that are not observations of the board -- a visual-odometry trajectory whose origin is the
# first camera pose, a tracker's poses with the target out of view in most rows -- put their
# origin in front of the camera in one reading by chance (all the camera moves forward; the camera
# sits on the target's axis), but seldom in view in nearly every row: only board poses with the
# board in view are evidence.  On seeded sets of each (pipeline.sim.conditions) the board-in-front
# rule alone read 12 of 60 trajectories and 29 of 60 out-of-view sets inverted; this one none.
CHEIRALITY_DECISIVE, CHEIRALITY_OTHER_MAX = 0.9, 0.5
VIEW_HALF_ANGLE_DEG = 60.0
VIEW_INCIDENCE_MAX_DEG = 75.0


def in_view(T_cam_board: np.ndarray) -> np.ndarray:
    """(n,) whether each pose's board origin lies in front of the camera (z > 0, OpenCV optical
    frame) within VIEW_HALF_ANGLE_DEG of its optical axis, the board's normal (its z axis) within
    VIEW_INCIDENCE_MAX_DEG of the line of sight either way."""
    t = T_cam_board[:, :3, 3]
    off = np.hypot(t[:, 0], t[:, 1])
    dist = np.linalg.norm(t, axis=1)
    facing = np.abs(np.einsum("ki,ki->k", T_cam_board[:, :3, 2], t))
    return (t[:, 2] > 0) & (off <= np.tan(np.radians(VIEW_HALF_ANGLE_DEG)) * t[:, 2]) & \
        (facing >= np.cos(np.radians(VIEW_INCIDENCE_MAX_DEG)) * dist)


def camera_direction_prior(T_file: np.ndarray) -> tuple[bool | None, str]:
    """(file holds T_board_cam?, why) from cheirality: read as T_cam_board, board poses have the
    board in view (`in_view`) in nearly every row (CHEIRALITY_DECISIVE) while the other reading
    has it in front (z > 0) in at most CHEIRALITY_OTHER_MAX of them.  None where neither reading
    looks like board poses with the board in view: a tie the data leave to the default."""
    T_inv = se3.inv(T_file)
    f, fi = float(np.mean(T_file[:, 2, 3] > 0)), float(np.mean(T_inv[:, 2, 3] > 0))
    v, vi = float(np.mean(in_view(T_file))), float(np.mean(in_view(T_inv)))
    if v >= CHEIRALITY_DECISIVE and fi <= CHEIRALITY_OTHER_MAX:
        return False, (f"the board is in view of the camera as T_cam_board ({v:.0%} of samples, "
                       f"in front in {fi:.0%} read inverted)")
    if vi >= CHEIRALITY_DECISIVE and f <= CHEIRALITY_OTHER_MAX:
        return True, (f"the board is in view of the camera only if the file holds T_board_cam "
                      f"({vi:.0%} of samples, in front in {f:.0%} as T_cam_board)")
    both = min(v, vi) >= CHEIRALITY_DECISIVE
    return None, ((f"cheirality undecided: the board is in view in both readings ({v:.0%} / "
                   f"{vi:.0%} of samples), as for a board facing the camera near its axis"
                   if both else
                   f"cheirality undecided: the rows are not board poses with the board in view in "
                   f"either reading (in view in {v:.0%} / {vi:.0%} of samples, in front in "
                   f"{f:.0%} / {fi:.0%})") + "; default T_cam_board")
