"""The camera model and its files: `CameraModel` (pinhole K, distortion, image size) with
projection and undistortion, `read_camera` and `write_camera`.

Units: pixels for K, image sizes and reprojection errors; OpenCV pixel convention (the centre of the
top-left pixel is (0, 0)); points in the camera's OpenCV optical frame in metres.  Distortion
coefficients follow OpenCV's order `(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, taux, tauy]]]])`,
or `(k1..k4)` for the fisheye model.

Files: `read_camera(path)` reads OpenCV FileStorage YAML in both the tutorial's and
cv2.FileStorage's form, ROS `camera_info` YAML and a NumPy `.npz` with `cameraMatrix`/`distCoeffs`;
`write_camera(path, camera, form="opencv"|"ros")` writes atomically.  Estimating a camera from
board detections is pipeline.images.intrinsics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import yaml

from pipeline.core.errors import InputError
from pipeline.core.fileio import write_text_atomic

MODELS = ("radtan5", "rational", "fisheye")
# Number of distortion coefficients accepted per model name.
_DIST_LEN = {"radtan5": 5, "rational": 8, "fisheye": 4, "thin-prism": 12, "tilted": 14}
_ROS_MODEL = {"radtan5": "plumb_bob", "rational": "rational_polynomial", "fisheye": "equidistant"}
_MODEL_FROM_ROS = {v: k for k, v in _ROS_MODEL.items()}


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
        import cv2   # here only: reading, writing and describing a camera need no OpenCV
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
