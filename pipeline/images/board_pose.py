"""Board poses `T_cam_board` from detections: planar PnP (IPPE, both solutions) refined by
Levenberg-Marquardt, with reprojection RMS and the planar two-fold ambiguity flagged.

Frames and units: `T_cam_board` maps board-frame points (metres; board frame as in
docs/conventions.md) into the camera's OpenCV optical frame; reprojection errors in pixels (OpenCV
pixel convention).

Drop reasons: a view whose detection failed keeps the detector's `Reason`; a view detected well
whose pose fails (too few corners for PnP, collinear, no solution, RMS too large, ambiguous when
asked to drop those) gets code `board-pose` with the figures in the detail.

Ambiguity: IPPE returns the two poses a planar target admits (a reflection of the board normal about
the line of sight).  When the board is small in the image or seen nearly fronto-parallel both
explain the corners almost equally well, and which one wins is decided by noise.  A pose is flagged
`ambiguous` when the second solution's RMS is less than `AMBIGUITY_RATIO` times the first's (the
ratio is that of the RMS values after choosing the better solution, before refinement) and it is
below `max_rms_px`.  With a well-conditioned view the ratio is typically 5-100; below 2 a few tenths
of a pixel of noise can swap the solutions.

Candidates: the poses a view admits, for pipeline.associate.ambiguity to choose among from the robot
motion (`BoardPose.candidates`, the first the pose chosen here).  A chessboard's corners carry no
identity, so its grid is the same under a turn of the board about its centre: 180 deg (and 90 deg
for a square grid), found from the board's own object points (`board_symmetries`).  The rotated
labelling's pose is the pose composed with that symmetry, `T_cam_board @ S`, with the same
reprojection error.  A planar target's second PnP solution (refined too) is a candidate when its
RMS is at most `max_rms_px` (with a chessboard, together with its turns).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core.reasons import Reason
from pipeline.core.se3 import T_from_rotvec, make_T, rotation_error_deg
from pipeline.images.camera import CameraModel

AMBIGUITY_RATIO = 2.0
DEFAULT_MAX_RMS_PX = 2.0


@dataclass(frozen=True)
class BoardPose:
    """One view's board pose.  `T_cam_board` is None when not `ok`; `rms_px` the refined
    reprojection RMS; `rms_alt_px` the RMS of IPPE's other solution (None if there was one only);
    `ambiguous` set per the module docstring; `reason` why the view was dropped, a `Reason`
    (None when ok).  `candidates`: the poses the view admits (module docstring), each a dict
    {"T_cam_board" (4x4), "turn_deg" (the board symmetry applied: 0, 90, 180 or 270),
    "second_pnp" (bool), "rms_px"}, the first being `T_cam_board`; empty when the view admits
    one pose only."""

    image: str
    T_cam_board: np.ndarray | None
    rms_px: float | None
    ambiguous: bool
    ok: bool
    reason: Reason | None
    rms_alt_px: float | None = None
    n_points: int = 0
    T_cam_board_alt: np.ndarray | None = None
    candidates: tuple = ()

    def __post_init__(self):
        if self.ok:
            if self.T_cam_board is None or np.asarray(self.T_cam_board).shape != (4, 4):
                raise ValueError("an ok BoardPose needs a 4x4 T_cam_board")
            if self.reason is not None:
                raise ValueError("an ok BoardPose has no drop reason")
        elif self.reason is None:
            raise ValueError("a dropped BoardPose needs a reason")
        if self.reason is not None and not isinstance(self.reason, Reason):
            raise ValueError(f"BoardPose {self.image}: reason must be a Reason, got {self.reason!r}")
        for name in ("T_cam_board", "T_cam_board_alt"):
            T = getattr(self, name)
            if T is not None:
                T = np.array(T, dtype=float)
                T.setflags(write=False)
                object.__setattr__(self, name, T)
        object.__setattr__(self, "candidates", tuple(_candidate(c) for c in self.candidates))

    @property
    def ambiguity_ratio(self) -> float | None:
        if self.rms_alt_px is None or self.rms_px is None:
            return None
        return float(self.rms_alt_px / max(self.rms_px, 1e-12))


def _rms(obj, img, rvec, tvec, camera: CameraModel) -> float:
    if camera.model == "fisheye":
        p, _ = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)
    else:
        p, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    return float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - img) ** 2, axis=1))))


def _T(rvec, tvec):
    return T_from_rotvec(np.asarray(tvec, float).reshape(3), np.asarray(rvec, float).reshape(3))


def _detector_reason(detection) -> Reason:
    """The failed detection's own Reason (a stored {code, detail} read back; bare text, from an
    object that is not a Detection, as the detail of `no-board`)."""
    r = getattr(detection, "reason", None)
    if isinstance(r, (Reason, dict)):
        return Reason.from_dict(r)
    return Reason("no-board", str(r) if r else "no board")


def _dropped(name: str, detail: str, n: int, rms=None, ambiguous=False, rms_alt=None,
             T_alt=None) -> BoardPose:
    return BoardPose(name, None, rms, ambiguous, False, Reason("board-pose", detail), rms_alt, n, T_alt)


def estimate_board_pose(detection, camera: CameraModel, max_rms_px: float = DEFAULT_MAX_RMS_PX,
                        min_points: int = 4, board=None) -> BoardPose:
    """`T_cam_board` of one detection (fields `image`, `ok`, `reason`, `corners_px`,
    `object_points_m`).  The board must be planar (z = 0 in the board frame).  `board` (a
    BoardSpec) adds its symmetries to the candidates (module docstring).

    Long because it walks the one PnP recipe step by step (checks, IPPE, LM, candidates)."""
    name = getattr(detection, "image", "") or ""
    if not getattr(detection, "ok", True):
        return BoardPose(name, None, None, False, False, _detector_reason(detection))
    img = np.asarray(detection.corners_px, dtype=np.float64).reshape(-1, 2)
    obj = np.asarray(detection.object_points_m, dtype=np.float64).reshape(-1, 3)
    n = img.shape[0]
    if n < min_points:
        return _dropped(name, f"too few corners: {n} < {min_points}", n)
    if np.abs(obj[:, 2]).max() > 1e-9:
        return _dropped(name, "board points are not planar (z != 0)", n)
    sv = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(axis=0), compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        return _dropped(name, "corners are collinear", n)

    if camera.model == "fisheye":
        # PnP on ideal (undistorted) pixels; errors are still measured in the real image.
        ideal = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), camera.K, camera.dist, P=camera.K)
        pts, K, D = ideal.reshape(-1, 2), camera.K, None
    else:
        pts, K, D = img, camera.K, camera.dist
    try:
        nsol, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, pts, K, D, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error as exc:
        return _dropped(name, f"PnP failed: {str(exc).strip()[:80]}", n)
    if not nsol:
        return _dropped(name, "PnP found no solution", n)
    sols = []
    for r, t in zip(rvecs, tvecs):
        if float(np.asarray(t).reshape(3)[2]) <= 0:
            continue  # board behind the camera: not a physical solution
        sols.append((_rms(obj, img, r, t, camera), r, t))
    if not sols:
        return _dropped(name, "PnP put the board behind the camera", n)
    sols.sort(key=lambda s: s[0])
    _, r0, t0 = sols[0]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    r, t = cv2.solvePnPRefineLM(obj, pts, K, D, r0.copy(), t0.copy(), criteria=crit)
    rms = _rms(obj, img, r, t, camera)
    if rms > sols[0][0]:  # LM never should worsen; keep IPPE's if it does
        r, t, rms = r0, t0, sols[0][0]
    rms_alt = T_alt = None
    ambiguous = False
    if len(sols) > 1:
        rms_alt = sols[1][0]
        T_alt = _T(sols[1][1], sols[1][2])
        ambiguous = rms_alt < AMBIGUITY_RATIO * max(sols[0][0], 1e-12) and rms_alt <= max_rms_px
    T = _T(r, t)
    if rms > max_rms_px:
        return _dropped(name, f"reprojection RMS {rms:.3f} px > {max_rms_px:g} px", n, rms, ambiguous,
                        rms_alt, T_alt)
    second = None
    if len(sols) > 1 and rms_alt <= max_rms_px:
        second = _refined(obj, img, pts, K, D, sols[1][1], sols[1][2], camera, crit)
        if second is not None and (second[1] > max_rms_px or _same_pose(second[0], T)):
            second = None
    cands = view_candidates(T, rms, second, board_symmetries(board) if board is not None else [])
    return BoardPose(name, T, rms, ambiguous, True, None, rms_alt, n, T_alt, cands)


def _refined(obj, img, pts, K, D, r0, t0, camera: CameraModel, crit):
    """(T, RMS px) of a PnP solution refined by Levenberg-Marquardt, or None if it fails."""
    try:
        r, t = cv2.solvePnPRefineLM(obj, pts, K, D, r0.copy(), t0.copy(), criteria=crit)
    except cv2.error:
        return None
    if float(np.asarray(t).reshape(3)[2]) <= 0:
        return None
    return _T(r, t), _rms(obj, img, r, t, camera)


def _same_pose(T1, T2, tol_deg: float = 0.5) -> bool:
    return bool(rotation_error_deg(T1, T2) < tol_deg)


def board_symmetries(board) -> list:
    """[(turn_deg, S)] for the turns of the board about its centre that map its corner grid onto
    itself where the corners carry no identity (a chessboard: 180 deg, and 90 / 270 deg for a
    square grid); S (4x4) maps board-frame points to the turned points.  Found from the board's
    own object points (pipeline.images.board), so it follows the board frame; [] otherwise."""
    if getattr(board, "type", None) != "chessboard":
        return []
    _, pts = board.object_points()
    c = pts.mean(axis=0)
    scale = float(np.ptp(pts[:, :2], axis=0).max()) or 1.0
    out = []
    for turn in (90, 180, 270):
        a = np.radians(turn)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        turned = (pts - c) @ R.T + c
        d = np.linalg.norm(turned[:, None, :] - pts[None, :, :], axis=-1).min(axis=1)
        if d.max() <= 1e-6 * scale:
            out.append((turn, make_T(R, c - R @ c)))
    return out


def view_candidates(T, rms, second, symmetries) -> tuple:
    """The candidate poses of a view (module docstring): `T` and, when given, the refined second
    PnP solution `second` = (T, rms), each also composed with every board symmetry
    [(turn_deg, S)]; () when the view admits `T` only."""
    sols = [(T, rms, False)] + ([] if second is None else [(second[0], second[1], True)])
    out = []
    for T_s, rms_s, alt in sols:
        for turn, S in [(0, None)] + list(symmetries):
            out.append({"T_cam_board": T_s if S is None else T_s @ S, "turn_deg": int(turn),
                        "second_pnp": alt, "rms_px": float(rms_s)})
    return tuple(out) if len(out) > 1 else ()


def _candidate(c) -> dict:
    """A candidate dict with a read-only float 4x4 pose (module docstring)."""
    T = np.array(c["T_cam_board"], dtype=float)
    if T.shape != (4, 4):
        raise ValueError("a board-pose candidate needs a 4x4 T_cam_board")
    T.setflags(write=False)
    return {"T_cam_board": T, "turn_deg": int(c.get("turn_deg", 0)),
            "second_pnp": bool(c.get("second_pnp", False)),
            "rms_px": None if c.get("rms_px") is None else float(c["rms_px"])}


def estimate_board_poses(detections, camera: CameraModel, max_rms_px: float = DEFAULT_MAX_RMS_PX,
                         drop_ambiguous: bool = False, min_points: int = 4,
                         board=None) -> list[BoardPose]:
    """One BoardPose per detection, in order.  Kept views have `ok`; each dropped one says why
    (the detector's reason for a failed detection; else `board-pose`: too few corners, RMS above
    `max_rms_px`, or ambiguity when `drop_ambiguous`).  `board`: see `estimate_board_pose`."""
    out = []
    for d in detections:
        p = estimate_board_pose(d, camera, max_rms_px=max_rms_px, min_points=min_points,
                                board=board)
        if p.ok and drop_ambiguous and p.ambiguous:
            p = _dropped(p.image, f"ambiguous planar pose: other solution RMS {p.rms_alt_px:.3f} px vs "
                                  f"{p.rms_px:.3f} px", p.n_points, p.rms_px, True, p.rms_alt_px,
                         p.T_cam_board_alt)
        out.append(p)
    return out


def keep_mask(poses) -> tuple[np.ndarray, dict]:
    """(keep mask, {image: Reason}) of a list of BoardPose: a keep-mask plus a reason per
    dropped view, the form every filter returns."""
    keep = np.array([p.ok for p in poses], dtype=bool)
    return keep, {p.image: p.reason for p in poses if not p.ok}
