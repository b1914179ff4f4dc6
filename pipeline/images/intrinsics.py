"""Camera intrinsics: the camera model, its files, and calibration from board detections.

Units: pixels for K, image sizes and reprojection errors; OpenCV pixel convention (the centre of the
top-left pixel is (0, 0)).  Distortion coefficients follow OpenCV's order
`(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, taux, tauy]]]])`, or `(k1..k4)` for the fisheye model.
Board poses found during calibration are `T_cam_board` (metres), board frame as in
docs/conventions.md.

Core: `CameraModel`, `calibrate_intrinsics(detections, ...) -> IntrinsicsResult` (no I/O).
Shell: `read_camera(path)` (OpenCV FileStorage YAML in both the tutorial's and cv2.FileStorage's
form, ROS `camera_info` YAML, a NumPy `.npz` with `cameraMatrix`/`distCoeffs`), `write_camera(path,
camera, form="opencv"|"ros")` written atomically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from pipeline.core.errors import DetectionError, InputError, SolveError
from pipeline.core.fileio import write_text_atomic

MODELS = ("radtan5", "rational", "fisheye")
# Number of distortion coefficients accepted per model name.
_DIST_LEN = {"radtan5": 5, "rational": 8, "fisheye": 4, "thin-prism": 12, "tilted": 14}
_ROS_MODEL = {"radtan5": "plumb_bob", "rational": "rational_polynomial", "fisheye": "equidistant"}
_MODEL_FROM_ROS = {v: k for k, v in _ROS_MODEL.items()}
# Names of calibrateCameraExtended's stdDeviationsIntrinsics entries, in its order.
_STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
              "s1", "s2", "s3", "s4", "taux", "tauy")
_FISHEYE_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")


def _model_for_len(n: int) -> str:
    """The model a bare coefficient count implies (fisheye only when a file says so: a 4-vector
    is OpenCV's (k1, k2, p1, p2) with k3 = 0)."""
    if n == 4:
        return "radtan5"
    for name, k in _DIST_LEN.items():
        if k == n:
            return name
    raise ValueError(f"no camera model has {n} distortion coefficients")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with lens distortion.  `K` 3x3 (fx, fy, cx, cy in pixels, skew 0),
    `dist` in OpenCV order, `width`/`height` the image size it applies to (None when a file did not
    say), `model` one of radtan5 | rational | fisheye (| thin-prism | tilted), `rms_px` the
    calibration's overall reprojection RMS when known."""

    K: np.ndarray
    dist: np.ndarray
    width: int | None
    height: int | None
    model: str = "radtan5"
    rms_px: float | None = None

    def __post_init__(self):
        K = np.array(self.K, dtype=float)
        dist = np.array(self.dist, dtype=float).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"CameraModel.K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0] != 0) \
                or K[2, 1] != 0:
            raise ValueError(f"CameraModel.K is not a camera matrix (fx, fy > 0, last row 0 0 1): "
                             f"{K.tolist()}")
        if self.model not in _DIST_LEN:
            raise ValueError(f"CameraModel.model must be one of {sorted(_DIST_LEN)}, got {self.model!r}")
        if not np.all(np.isfinite(dist)):
            raise ValueError("CameraModel.dist has non-finite values")
        want = _DIST_LEN[self.model]
        if self.model == "fisheye":
            if dist.size != 4:
                raise ValueError(f"fisheye model needs 4 distortion coefficients, got {dist.size}")
        elif dist.size > want:
            raise ValueError(f"model {self.model} takes at most {want} distortion coefficients, "
                             f"got {dist.size}")
        elif dist.size < want:
            dist = np.concatenate([dist, np.zeros(want - dist.size)])
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None:
                if int(v) != v or v <= 0:
                    raise ValueError(f"CameraModel.{name} must be a positive integer, got {v!r}")
                object.__setattr__(self, name, int(v))
        if self.rms_px is not None:
            object.__setattr__(self, "rms_px", float(self.rms_px))
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)

    fx = property(lambda self: float(self.K[0, 0]))
    fy = property(lambda self: float(self.K[1, 1]))
    cx = property(lambda self: float(self.K[0, 2]))
    cy = property(lambda self: float(self.K[1, 2]))

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) or None."""
        if self.width is None or self.height is None:
            return None
        return (self.width, self.height)

    @classmethod
    def from_params(cls, fx, fy, cx, cy, dist=(), width=None, height=None, model=None, rms_px=None):
        dist = np.asarray(dist, dtype=float).reshape(-1)
        if model is None:
            model = _model_for_len(dist.size) if dist.size else "radtan5"
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(K, dist, width, height, model, rms_px)

    def to_dict(self) -> dict:
        """The `camera:` mapping of ground_truth.yaml / result files."""
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "dist": [float(v) for v in self.dist], "width": self.width, "height": self.height,
                "model": self.model}

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame (metres, z > 0) -> (N, 2) pixels."""
        import cv2
        P = np.ascontiguousarray(np.asarray(points_cam, dtype=float).reshape(-1, 1, 3))
        z = np.zeros(3)
        if self.model == "fisheye":
            uv, _ = cv2.fisheye.projectPoints(P, z, z, self.K, self.dist)
        else:
            uv, _ = cv2.projectPoints(P, z, z, self.K, self.dist)
        return uv.reshape(-1, 2)

    def normalize(self, pixels: np.ndarray, iterations: int = 100) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) ideal normalised coordinates (x/z, y/z).  More
        iterations than OpenCV's default of 5: the default leaves ~0.1 px errors at the image
        corners for strong distortion, which matters for the renderer's ground truth."""
        import cv2
        uv = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        if self.model == "fisheye":
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-12)
            xy = cv2.fisheye.undistortPoints(uv, self.K, self.dist, criteria=crit)
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-12)
            xy = cv2.undistortPoints(uv, self.K, self.dist, criteria=crit)
        return xy.reshape(-1, 2)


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
    import cv2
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


def _solve(obj, img, image_size, model, flags, K0=None, dist0=None):
    """One calibration: returns (rms, K, dist, rvecs, tvecs, per_view_rms, std_dict)."""
    import cv2
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if model == "fisheye":
        objf = [o.reshape(-1, 1, 3) for o in obj]
        imgf = [i.reshape(-1, 1, 2) for i in img]
        K = np.eye(3) if K0 is None else K0.copy()
        D = np.zeros((4, 1)) if dist0 is None else dist0.reshape(4, 1).copy()
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(objf, imgf, tuple(image_size), K, D,
                                                        flags=flags, criteria=crit)
        per_view = []
        for o, i, r, t in zip(objf, imgf, rvecs, tvecs):
            p, _ = cv2.fisheye.projectPoints(o, r, t, K, D)
            per_view.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - i.reshape(-1, 2)) ** 2,
                                                             axis=1)))))
        return float(rms), K, D.reshape(-1), rvecs, tvecs, np.array(per_view), {}
    K = np.eye(3) if K0 is None else K0.copy()  # FIX_ASPECT_RATIO keeps fx/fy of the input: 1
    ndist = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
    D = np.zeros(ndist)
    if flags == 0:
        # calibrateCameraExtended takes twice calibrateCamera's time for the same solve; its
        # per-view errors and intrinsic standard deviations are computed here from the same
        # solution (`_spread`), equal to OpenCV's to ~1e-6 relative.
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(image_size), K, D,
                                                      flags=flags, criteria=crit)
        D = np.asarray(D, float).reshape(-1)[:ndist]
        spread = _spread(obj, img, K, D, rvecs, tvecs)
        if spread is not None:
            per_view, std_in = spread
            std = {n: float(v) for n, v in zip(_STD_NAMES[: 4 + ndist], std_in)}
            return float(rms), K, D, rvecs, tvecs, per_view, std
        D = np.zeros(ndist)
    rms, K, D, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, tuple(image_size), K, D, flags=flags, criteria=crit)
    D = np.asarray(D).reshape(-1)[:ndist]
    std_in = np.asarray(std_in).reshape(-1)
    names = _STD_NAMES[: 4 + ndist]
    std = {n: float(s) for n, s in zip(names, std_in[: len(names)])}
    return float(rms), K, D, rvecs, tvecs, np.asarray(per_view).reshape(-1), std


def _spread(obj, img, K, dist, rvecs, tvecs):
    """(per-view RMS px, one standard deviation of fx, fy, cx, cy, k1, k2, p1, p2, k3) of a
    radtan5 calibration with every one of those parameters free, as calibrateCameraExtended
    defines them: sqrt(diag((J^T J)^-1) * sigma^2) over the intrinsics and every view's pose, with
    sigma^2 = sum of squared residuals / (2 * corners - parameters).  The intrinsic block of the
    inverse comes from the Schur complement of the per-view pose blocks.  None when the normal
    matrix is singular or there are no degrees of freedom left (the caller asks OpenCV instead)."""
    import cv2

    ni = 4 + len(dist)
    A = np.zeros((ni, ni))
    e2, n_pts, per_view = 0.0, 0, []
    try:
        for o, u, r, t in zip(obj, img, rvecs, tvecs):
            o = np.asarray(o, np.float64).reshape(-1, 3)
            p, J = cv2.projectPoints(o, r, t, K, dist)
            e = p.reshape(-1, 2) - np.asarray(u, np.float64).reshape(-1, 2)
            se = float(np.sum(e ** 2))
            per_view.append(np.sqrt(se / len(o)))
            e2 += se
            n_pts += len(o)
            Je, Ji = J[:, :6], J[:, 6:6 + ni]        # view pose | fx fy cx cy, distortion
            B = Ji.T @ Je
            A += Ji.T @ Ji - B @ np.linalg.solve(Je.T @ Je, B.T)
        dof = 2 * n_pts - (ni + 6 * len(obj))
        if dof <= 0:
            return None
        var = np.diag(np.linalg.inv(A)) * (e2 / dof)
    except (np.linalg.LinAlgError, cv2.error):
        return None
    if not np.all(np.isfinite(var)) or np.any(var < 0):
        return None
    return np.asarray(per_view), np.sqrt(var)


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

    from pipeline.core.se3 import T_from_rotvec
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
    except Exception as exc:  # cv2.error: degenerate views, fisheye divergence
        import cv2
        if not isinstance(exc, cv2.error):
            raise
        raise SolveError(f"OpenCV calibration failed ({model} model): "
                         f"{str(exc).strip().splitlines()[-1][:120]}",
                         figures={"views": len(used), "corners": int(sum(len(o) for o in obj)),
                                  "round": rounds}) from None


# ------------------------------------------------------------------------------------ files

def _opencv_matrix_constructor(loader, node):
    m = loader.construct_mapping(node, deep=True)
    data = np.asarray(m.get("data", []), dtype=float)
    rows, cols = int(m.get("rows", 1)), int(m.get("cols", data.size))
    if data.size != rows * cols:
        raise ValueError(f"opencv-matrix with rows={rows} cols={cols} holds {data.size} values")
    return data.reshape(rows, cols)


def _yaml_load_opencv(text: str):
    """Parse OpenCV FileStorage YAML (a `%YAML:1.0` first line and `!!opencv-matrix` tags) or plain
    YAML with PyYAML."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix_constructor)
    Loader.add_constructor("!opencv-matrix", _opencv_matrix_constructor)
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        # OpenCV writes `%YAML:1.0` (and the tutorials `%YAML 1.0`), which PyYAML rejects or warns on.
        lines = lines[1:]
    return yaml.load("\n".join(lines), Loader=Loader)


def _matrix(value, name, path, shape=None):
    """Accept an opencv-matrix, a ROS {rows, cols, data} mapping or a nested/flat list."""
    if isinstance(value, dict):
        if "data" not in value:
            raise InputError("expected a matrix with 'data'", path=path, field=name)
        data = np.asarray(value["data"], dtype=float)
        rows = int(value.get("rows", 1))
        cols = int(value.get("cols", data.size // max(rows, 1)))
        if data.size != rows * cols:
            raise InputError(f"rows={rows} cols={cols} but {data.size} values", path=path, field=name)
        value = data.reshape(rows, cols)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected numbers, got {value!r}", path=path, field=name) from None
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise InputError(f"expected {shape[0]}x{shape[1]} values, got {arr.size}", path=path,
                             field=name)
        arr = arr.reshape(shape)
    return arr


def read_camera(path, image_size=None) -> CameraModel:
    """Read a camera file: OpenCV FileStorage YAML/JSON-less YAML (`camera_matrix`,
    `distortion_coefficients`, `image_width`, `image_height`, optional `distortion_model`,
    `avg_reprojection_error`/`rms_px`), ROS camera_info YAML (`camera_matrix: {rows, cols, data}`,
    `distortion_model: plumb_bob|rational_polynomial|equidistant`; also a dumped CameraInfo message
    with `K`/`D` (ROS 1) or `k`/`d` (ROS 2) and `width`/`height`), a ground-truth style mapping
    `{fx, fy, cx, cy, dist, width, height}` (optionally under a `camera:` key), or an `.npz` with
    `cameraMatrix` and `distCoeffs` (its image size comes from `image_size` or stays unknown)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("camera file not found", path=str(path))
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path) as z:
                keys = set(z.files)
                k_key = next((k for k in ("cameraMatrix", "camera_matrix", "K", "mtx") if k in keys), None)
                d_key = next((k for k in ("distCoeffs", "dist_coeffs", "dist", "D") if k in keys), None)
                if k_key is None:
                    raise InputError(f"no camera matrix (cameraMatrix) among {sorted(keys)}", path=str(path))
                K = _matrix(z[k_key], k_key, str(path), (3, 3))
                D = np.asarray(z[d_key], dtype=float).reshape(-1) if d_key else np.zeros(5)
        except (OSError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"not a readable .npz file: {exc}", path=str(path)) from None
        w, h = (image_size if image_size is not None else (None, None))
        return _make(K, D, w, h, None, None, str(path))
    try:
        text = path.read_text(encoding="utf-8")
        data = _yaml_load_opencv(text)
    except Exception as exc:  # yaml errors, decoding errors
        raise InputError(f"not a readable camera YAML file: {str(exc).splitlines()[0]}",
                         path=str(path)) from None
    return camera_from_mapping(data, str(path), image_size)


def camera_from_mapping(data, path: str = "<mapping>", image_size=None) -> CameraModel:
    """Build a CameraModel from a parsed camera file (any of `read_camera`'s YAML forms)."""
    if not isinstance(data, dict):
        raise InputError("expected a mapping with camera_matrix/distortion_coefficients", path=path)
    if "camera" in data and isinstance(data["camera"], dict) and "camera_matrix" not in data:
        data = data["camera"]
    rms = data.get("rms_px", data.get("avg_reprojection_error"))
    model = data.get("distortion_model", data.get("model"))
    if model is not None:
        model = _MODEL_FROM_ROS.get(str(model), str(model))
        if model not in _DIST_LEN:
            raise InputError(f"unknown distortion model {model!r}; expected plumb_bob, "
                             f"rational_polynomial, equidistant or {', '.join(MODELS)}",
                             path=path, field="distortion_model")
    w = data.get("image_width", data.get("width"))
    h = data.get("image_height", data.get("height"))
    key = next((k for k in ("camera_matrix", "K", "k") if k in data), None)
    if key is not None:
        # `K`/`D` (ROS 1 message) and `k`/`d` (ROS 2 message) hold flat row-major lists.
        K = _matrix(data[key], key, path, (3, 3))
        dkey = next((k for k in ("distortion_coefficients", "dist_coeffs", "D", "d") if k in data), None)
        D = _matrix(data[dkey], dkey, path).reshape(-1) if dkey else np.zeros(5)
    elif all(k in data for k in ("fx", "fy", "cx", "cy")):
        K = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], dtype=float)
        D = _matrix(data.get("dist", []), "dist", path).reshape(-1)
    else:
        raise InputError("no camera_matrix (or fx, fy, cx, cy) found", path=path, field="camera_matrix")
    if image_size is not None and (w is None or h is None):
        w, h = image_size
    return _make(K, D, w, h, model, rms, path)


def _make(K, D, w, h, model, rms, path):
    D = np.asarray(D, dtype=float).reshape(-1)
    if model is None:
        try:
            model = _model_for_len(D.size) if D.size else "radtan5"
        except ValueError:
            raise InputError(f"{D.size} distortion coefficients fit no camera model (4, 5, 8, 12, 14)",
                             path=path, field="distortion_coefficients") from None
    if model != "fisheye" and D.size == 4:
        pass  # (k1, k2, p1, p2): padded with k3 = 0 by CameraModel
    try:
        return CameraModel(K, D, None if w is None else int(w), None if h is None else int(h), model,
                           None if rms is None else float(rms))
    except ValueError as exc:
        raise InputError(str(exc), path=path) from None




def _fmt(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ".nan"


def _opencv_matrix_text(name: str, M: np.ndarray) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    data = ", ".join(_fmt(v) for v in M.reshape(-1))
    return (f"{name}: !!opencv-matrix\n   rows: {M.shape[0]}\n   cols: {M.shape[1]}\n   dt: d\n"
            f"   data: [ {data} ]\n")


def camera_text(camera: CameraModel, form: str = "opencv", extra: Mapping | None = None) -> str:
    """The text of a camera file: `opencv` (FileStorage YAML, readable by cv2.FileStorage) or `ros`
    (camera_info YAML)."""
    if form == "opencv":
        out = ["%YAML:1.0", "---"]
        if camera.width is not None:
            out.append(f"image_width: {camera.width}")
            out.append(f"image_height: {camera.height}")
        text = "\n".join(out) + "\n"
        text += _opencv_matrix_text("camera_matrix", camera.K)
        text += _opencv_matrix_text("distortion_coefficients", camera.dist.reshape(1, -1))
        text += f'distortion_model: "{camera.model}"\n'
        if camera.rms_px is not None:
            text += f"avg_reprojection_error: {_fmt(camera.rms_px)}\n"
        for k, v in (extra or {}).items():
            text += f"{k}: {_fmt(v) if isinstance(v, float) else v}\n"
        return text
    if form == "ros":
        import yaml
        if camera.model not in _ROS_MODEL:
            raise InputError(f"model {camera.model} has no ROS camera_info name")
        P = np.hstack([camera.K, np.zeros((3, 1))])
        doc = {
            "image_width": camera.width, "image_height": camera.height,
            "camera_name": str((extra or {}).get("camera_name", "camera")),
            "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in camera.K.reshape(-1)]},
            "distortion_model": _ROS_MODEL[camera.model],
            "distortion_coefficients": {"rows": 1, "cols": int(camera.dist.size),
                                        "data": [float(v) for v in camera.dist]},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).reshape(-1)]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.reshape(-1)]},
        }
        if camera.rms_px is not None:
            doc["rms_px"] = camera.rms_px
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    raise InputError(f"unknown camera file form {form!r}; expected opencv or ros", field="form")


def write_camera(path, camera: CameraModel, form: str = "opencv", extra: Mapping | None = None,
                 fsync: bool = True):
    """Write `camera` atomically as OpenCV FileStorage YAML (`form="opencv"`) or ROS camera_info
    (`fsync=False` for a stage product in the work folder)."""
    write_text_atomic(Path(path), camera_text(camera, form, extra), fsync=fsync)
    return Path(path)
