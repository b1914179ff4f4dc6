"""Camera intrinsics from board detections: `calibrate_intrinsics(detections, ...) ->
IntrinsicsResult` (OpenCV's calibrateCamera / fisheye.calibrate, with outlier views rejected), the
parameters' standard deviations and the image coverage of the corners.  No I/O: the camera files
are pipeline.images.camera.

Units: pixels for K, image sizes and reprojection errors; OpenCV pixel convention (the centre of the
top-left pixel is (0, 0)).  Board poses found during calibration are `T_cam_board` (metres), board
frame as in docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from pipeline.core.errors import DetectionError, InputError, SolveError
from pipeline.core.se3 import T_from_rotvec
from pipeline.images.camera import MODELS, CameraModel

# Names of calibrateCameraExtended's stdDeviationsIntrinsics entries, in its order.
_STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
              "s1", "s2", "s3", "s4", "taux", "tauy")


@dataclass(frozen=True)
class IntrinsicsResult:
    """What `calibrate_intrinsics` found.  `per_view_rms_px` holds every view used in the final
    solve; `rejected` every detection left out, with the reason; `std` one standard deviation of each
    estimated parameter (same units as the parameter); `coverage` the fraction of a
    `coverage_grid` (cols, rows) of image cells that hold at least one corner over all used views;
    `T_cam_board` the per-view board poses of the final solve (metres)."""

    camera: CameraModel
    per_view_rms_px: dict
    rejected: dict
    std: dict
    coverage: float
    coverage_grid: tuple
    T_cam_board: dict = field(default_factory=dict)
    flags: int = 0
    iterations: int = 1

    def __post_init__(self):
        if not 0.0 <= self.coverage <= 1.0:
            raise ValueError(f"coverage must be in [0, 1], got {self.coverage}")
        if set(self.per_view_rms_px) & set(self.rejected):
            raise ValueError("a view cannot be both used and rejected")


# ------------------------------------------------------------------------------------ calibration

def corner_coverage(corner_sets: Sequence[np.ndarray], image_size, cells_x: int = 12) -> tuple:
    """Fraction of image grid cells (cells_x across, square-ish cells) holding a corner in any view.
    Returns (fraction, (cells_x, cells_y))."""
    w, h = image_size
    cells_y = max(1, int(round(cells_x * h / w)))
    hit = np.zeros((cells_y, cells_x), dtype=bool)
    for c in corner_sets:
        c = np.asarray(c, dtype=float).reshape(-1, 2)
        ix = np.clip((c[:, 0] + 0.5) * cells_x / w, 0, cells_x - 1).astype(int)
        iy = np.clip((c[:, 1] + 0.5) * cells_y / h, 0, cells_y - 1).astype(int)
        hit[iy, ix] = True
    return float(hit.mean()), (cells_x, cells_y)


def _flags(model: str, fix_aspect: bool, zero_tangential: bool):
    if model == "fisheye":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        return flags
    flags = 0
    if model == "rational":
        flags |= cv2.CALIB_RATIONAL_MODEL
    elif model != "radtan5":
        raise InputError(f"unknown camera model {model!r}; expected one of {', '.join(MODELS)}",
                         field="model")
    if fix_aspect:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    return flags


def _solve(obj, img, image_size, model, flags):
    """One calibration: returns (rms, K, dist, rvecs, tvecs, per_view_rms, std_dict)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if model == "fisheye":
        objf = [o.reshape(-1, 1, 3) for o in obj]
        imgf = [i.reshape(-1, 1, 2) for i in img]
        K, D = np.eye(3), np.zeros((4, 1))
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(objf, imgf, tuple(image_size), K, D,
                                                        flags=flags, criteria=crit)
        per_view = []
        for o, i, r, t in zip(objf, imgf, rvecs, tvecs):
            p, _ = cv2.fisheye.projectPoints(o, r, t, K, D)
            per_view.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - i.reshape(-1, 2)) ** 2,
                                                             axis=1)))))
        return float(rms), K, D.reshape(-1), rvecs, tvecs, np.array(per_view), {}
    K = np.eye(3)  # FIX_ASPECT_RATIO keeps fx/fy of the input: 1
    ndist = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D = np.zeros(ndist)
    rms, K, D, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, tuple(image_size), K, D, flags=flags, criteria=crit)
    D = np.asarray(D).reshape(-1)[:ndist]
    std_in = np.asarray(std_in).reshape(-1)
    names = _STD_NAMES[: 4 + ndist]
    std = {n: float(s) for n, s in zip(names, std_in[: len(names)])}
    return float(rms), K, D, rvecs, tvecs, np.asarray(per_view).reshape(-1), std


def calibrate_intrinsics(detections, image_size=None, model: str = "radtan5", fix_aspect: bool = False,
                         zero_tangential: bool = False, reject_sigma: float | None = 3.0,
                         min_views: int = 4, min_corners: int = 6,
                         max_rejection_rounds: int = 5,
                         reject_floor_px: float = 0.3) -> IntrinsicsResult:
    """Calibrate a camera from board detections (objects with `image`, `ok`, `reason`, `image_size`,
    `corners_px`, `object_points_m`).

    `model`: radtan5 (k1 k2 p1 p2 k3, the default: stable with the 10-30 views of a hand-eye set),
    rational (8 coefficients, needs many well spread views), fisheye.  Outlier views are rejected
    iteratively: a view whose RMS exceeds max(median + reject_sigma * 1.4826 * MAD, 2 * median,
    reject_floor_px) of the current solve is dropped (with that reason), and the solve repeated,
    while at least `min_views` remain.  The floor keeps sub-0.3 px views (excellent by any real
    standard) from being called outliers when the spread is tiny, as on rendered images.
    `reject_sigma=None` disables rejection.

    Raises DetectionError when fewer than `min_views` views are usable, InputError on mixed image
    sizes or an unknown model, SolveError when OpenCV's solver itself fails.
    """
    if model not in MODELS:
        raise InputError(f"unknown camera model {model!r}; expected one of {', '.join(MODELS)}",
                         field="model")
    flags = _flags(model, fix_aspect, zero_tangential)
    views, rejected, sizes = _usable_views(detections, min_corners)
    if len(views) < min_views:
        raise _too_few_views(len(views), rejected, min_views)
    image_size = _one_image_size(image_size, sizes)
    used, rounds, outliers, (rms, K, D, rvecs, tvecs, per_view, std) = _solve_rejecting(
        views, image_size, model, flags, reject_sigma, max_rejection_rounds, min_views, reject_floor_px)
    rejected.update(outliers)

    camera = CameraModel(K, D, int(image_size[0]), int(image_size[1]), model, rms)
    names = [views[i][0] for i in used]
    poses = {n: T_from_rotvec(np.asarray(t).reshape(3), np.asarray(r).reshape(3))
             for n, r, t in zip(names, rvecs, tvecs)}
    cov, grid = corner_coverage([views[i][2] for i in used], image_size)
    return IntrinsicsResult(camera=camera,
                            per_view_rms_px={n: float(e) for n, e in zip(names, per_view)},
                            rejected=rejected, std=std, coverage=cov, coverage_grid=grid,
                            T_cam_board=poses, flags=int(flags), iterations=rounds)


def _reason_text(reason) -> str:
    """The words of a detection's reason: a Reason's detail, or the text itself."""
    return getattr(reason, "detail", None) or str(reason)


def _usable_views(detections, min_corners: int):
    """([(name, object points (N,3), pixels (N,2))] of the views calibration can use,
    {name: why} of the others, the set of image sizes the used views give)."""
    rejected: dict[str, str] = {}
    views = []
    sizes = set()
    for i, d in enumerate(detections):
        name = getattr(d, "image", None) or f"view_{i:03d}"
        if not getattr(d, "ok", True):
            r = getattr(d, "reason", None)
            rejected[name] = f"detection failed: {_reason_text(r) if r else 'no board'}"
            continue
        corners = np.asarray(d.corners_px, dtype=np.float64).reshape(-1, 2)
        obj = np.asarray(d.object_points_m, dtype=np.float64).reshape(-1, 3)
        if corners.shape[0] != obj.shape[0]:
            raise InputError(f"detection of {name}: {corners.shape[0]} corners but {obj.shape[0]} "
                             f"object points")
        if corners.shape[0] < min_corners:
            rejected[name] = f"too few corners: {corners.shape[0]} < {min_corners}"
            continue
        # Collinear corners (a single row of a ChArUco board) give no homography.
        centred = obj[:, :2] - obj[:, :2].mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv.size < 2 or sv[1] < 1e-6 * max(sv[0], 1e-12):
            rejected[name] = "corners are collinear"
            continue
        if getattr(d, "image_size", None) is not None:
            sizes.add(tuple(int(v) for v in d.image_size))
        views.append((name, obj, corners))
    return views, rejected, sizes


def _too_few_views(n_views: int, rejected: dict, min_views: int) -> DetectionError:
    reasons = {}
    for r in rejected.values():
        key = r.split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return DetectionError(
        f"only {n_views} usable board views for intrinsics, need at least {min_views} "
        f"(of {n_views + len(rejected)} images; dropped: "
        f"{', '.join(f'{k} {v}' for k, v in reasons.items()) or 'none'})")


def _one_image_size(image_size, sizes: set) -> tuple:
    """The image size the calibration is for: the given one (which the views must match) or the
    views' one size."""
    if image_size is None:
        if len(sizes) > 1:
            raise InputError(f"images of different sizes {sorted(sizes)}: intrinsics need one camera "
                             f"resolution")
        if not sizes:
            raise InputError("image size unknown: no detection carries one; pass image_size")
        return sizes.pop()
    if sizes and sizes != {tuple(image_size)}:
        raise InputError(f"image_size {tuple(image_size)} differs from the detections' {sorted(sizes)}")
    return image_size


def _solve_rejecting(views, image_size, model: str, flags: int, reject_sigma, max_rounds: int,
                     min_views: int, floor_px: float):
    """Solve, drop the outlier views (see calibrate_intrinsics), solve again, while any are found
    and enough views remain.  Returns (indices of the views used, rounds, {name: why} of the
    outliers in the order found, the last `_solve` output)."""
    used = list(range(len(views)))
    outliers: dict[str, str] = {}
    rounds = 0
    while True:
        rounds += 1
        solved = _solve_round(views, used, image_size, model, flags, rounds)
        if reject_sigma is None or rounds > max_rounds:
            break
        per_view = solved[5]
        med = float(np.median(per_view))
        mad = float(np.median(np.abs(per_view - med))) * 1.4826
        thr = max(med + reject_sigma * mad, 2.0 * med, floor_px)
        bad = [k for k, e in enumerate(per_view) if e > thr]
        if not bad or len(used) - len(bad) < min_views:
            break
        for k in bad:
            outliers[views[used[k]][0]] = (f"outlier view: RMS {per_view[k]:.3f} px > threshold "
                                           f"{thr:.3f} px (median {med:.3f} px, round {rounds})")
        used = [u for k, u in enumerate(used) if k not in set(bad)]
    return used, rounds, outliers, solved


def _solve_round(views, used, image_size, model: str, flags: int, rounds: int):
    """`_solve` on the views `used`; OpenCV's failure as a SolveError with the figures."""
    obj = [views[i][1].astype(np.float32) for i in used]
    img = [views[i][2].astype(np.float32) for i in used]
    try:
        return _solve(obj, img, image_size, model, flags)
    except cv2.error as exc:  # degenerate views, fisheye divergence
        raise SolveError(f"OpenCV calibration failed ({model} model): "
                         f"{str(exc).strip().splitlines()[-1][:120]}",
                         figures={"views": len(used), "corners": int(sum(len(o) for o in obj)),
                                  "round": rounds}) from None
