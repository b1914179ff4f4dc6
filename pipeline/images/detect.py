"""Board detection: image -> corner ids, pixel positions and board-frame object points.

Units and frames: `corners_px` in pixels of the full-resolution image (OpenCV convention: the centre
of the top-left pixel is (0, 0), x right, y down); `object_points_m` in metres in the board frame of
`pipeline.images.board` (origin top-left, x along the first row, y down, z into the board; see
docs/conventions.md).  Corner ids are the board's ids (see docs/boards.md): ChArUco corner ids,
`marker_id * 4 + corner` for ArUco, and the row-major inner-corner index for a chessboard.

Every unusable view carries a `Reason` (pipeline.core.reasons): one code, and the whole sentence
with its figures as the detail.

Chessboard orientation.  A chessboard's corner grid is symmetric under a 180-degree turn (and under
90-degree turns when it is square), so the detector alone cannot tell corner 0 from the last corner;
OpenCV may return either order.  We enforce one canonical order per image: among the symmetric
relabelings, the one whose board x axis (corner 0 -> corner 1, averaged over the grid) points most
along the image direction (1, -1)/sqrt(2), i.e. right and/or up in the image (for a square grid:
along (1, 0), i.e. to the right).  For a board held roughly upright this puts corner 0 at the
top-left (x to the right) or bottom-left (x up).  The rule is only the starting guess: it cannot
follow a camera that rolls past 90 deg between views, so pipeline.associate.ambiguity chooses each
view's labelling from the robot motion (the board-pose stage offers every turned labelling as a
candidate pose), and `relabel_chessboard` turns a detection's labels to the chosen one.

ArUco marker corners are left unrefined by default (OpenCV's default): that reproduces OpenCV's
tutorial gold corners (max 1.0 px) and gave the lowest homography residual of none/subpix on the
tutorial grid photo (0.79 vs 0.94 px; contour 0.50), while subpix is better on clean rendered views
(0.19 vs 0.66 px mean): `DetectorSettings(marker_refinement=...)` chooses.  ChArUco and chessboard
corners are always sub-pixel refined (CharucoDetector, cornerSubPix).

Core (`detect_image`) is pure: an array in, a `Detection` out.  The shell (`detect_folder`) reads
files, runs a process pool, caches results by image content and writes detections files.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import os
import stat
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, Iterable, NamedTuple, Sequence

import numpy as np

from pipeline.images.board import (BoardSpec, PREDEFINED_DICTIONARIES, board_key, board_to_dict, build_board,
                    canonical_dictionary_name, describe_board, get_dictionary, load_board,
                    marker_object_points)
from pipeline.core.errors import DetectionError, InputError
from pipeline.core.fileio import write_text_atomic
from pipeline.core.reasons import Reason, count_reasons

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# Bounds on one photo, checked before it is read (file size) and before it is decoded (the pixel
# count its header declares): 2^28 pixels is a 16k x 16k sensor, beyond any calibration camera,
# and under 1 GB decoded as 8-bit colour.
MAX_IMAGE_PIXELS = 1 << 28
MAX_IMAGE_BYTES = 1 << 30
# OpenCV's own decoder limit, the same bound (read when cv2 is first imported in this process).
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS))
# 2: `reason` is {code, detail} (schema-1 files, free text, are still read).
SCHEMA = 2
# Part of the cache key: entries of an older version are recomputed, never read (2: Reason form).
CACHE_VERSION = 2


# --- data ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DetectorSettings:
    """Everything besides the board that changes a detection (part of the cache key).

    min_corners: least corners for a usable view (None: per board type, see `min_corners_for`).
    marker_refinement: ArUco marker corner refinement: none (OpenCV default) | subpix | contour.
    blur_threshold: variance of the Laplacian of the 8-bit grey image below which a failed image is
        reported as blurred.
    chessboard_fallback: try the classic findChessboardCorners + cornerSubPix when the SB detector
        finds nothing.
    refine_grid: recover missed grid-board markers with refineDetectedMarkers.
    inpaint_overlays: when a colour image fails and carries strongly coloured drawings (burned-in
        detection overlays), inpaint those pixels and try once more (off by default: the repaired
        pixels can shift corners; a view recovered this way says so in no field, so opt in knowingly).
    """

    min_corners: int | None = None
    marker_refinement: str = "none"
    blur_threshold: float = 20.0
    chessboard_fallback: bool = True
    refine_grid: bool = True
    inpaint_overlays: bool = False

    def __post_init__(self):
        if self.marker_refinement not in ("none", "subpix", "contour"):
            raise InputError("expected none, subpix or contour", field="marker_refinement")
        if self.min_corners is not None and (not isinstance(self.min_corners, int) or self.min_corners < 1):
            raise InputError("expected a positive integer", field="min_corners")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def min_corners_for(board: BoardSpec, settings: DetectorSettings) -> int:
    """Corners a view needs: ChArUco 6 (a homography plus slack), ArUco 4 (one marker), chessboard all."""
    if settings.min_corners is not None:
        return settings.min_corners
    if board.type == "charuco":
        return 6
    if board.type == "chessboard":
        return board.max_points
    return 4


def _frozen_array(a, dtype, shape_tail) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Detection:
    """One image's board observation.

    image: file name (or the name passed to detect_image); sha256: of the file bytes ("" for arrays);
    ok: usable view; reason: why not, a `Reason` (None when ok); image_size: (width, height) px ((0, 0) when not
    decoded); corners_px (N,2) float64; ids (N,) int64 board corner ids, ascending; object_points_m
    (N,3) float64 board frame; count = N.  Extra: marker_ids (M,) / marker_corners_px (M,4,2) for
    marker boards (every marker of the board's dictionary seen, on the board or not);
    sharpness: variance of the Laplacian when it was computed (failures) else None;
    from_cache: whether this came from the cache (not part of equality);
    thumbnail_jpeg: a JPEG of the photo THUMB_WIDTH px wide, made by `detect_file` from the image it
    had decoded anyway (the report draws it instead of decoding the photo again; not part of
    equality, not in `to_dict`; None for arrays and undecodable files).
    """

    image: str
    sha256: str
    ok: bool
    reason: Reason | None
    image_size: tuple[int, int]
    corners_px: np.ndarray
    ids: np.ndarray
    object_points_m: np.ndarray
    count: int
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    marker_corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    sharpness: float | None = None
    from_cache: bool = False
    thumbnail_jpeg: bytes | None = field(default=None, repr=False)

    def __post_init__(self):
        s = object.__setattr__
        s(self, "corners_px", _frozen_array(self.corners_px, np.float64, (2,)))
        s(self, "ids", _frozen_array(self.ids, np.int64, ()))
        s(self, "object_points_m", _frozen_array(self.object_points_m, np.float64, (3,)))
        s(self, "marker_ids", _frozen_array(self.marker_ids, np.int64, ()))
        s(self, "marker_corners_px", _frozen_array(self.marker_corners_px, np.float64, (4, 2)))
        s(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        n = self.corners_px.shape[0]
        if self.corners_px.shape != (n, 2) or self.ids.shape != (n,) or self.object_points_m.shape != (n, 3):
            raise ValueError(f"Detection {self.image}: corners {self.corners_px.shape}, ids {self.ids.shape}, "
                             f"object points {self.object_points_m.shape} must be (N,2), (N,), (N,3)")
        if self.count != n:
            raise ValueError(f"Detection {self.image}: count {self.count} != {n} corners")
        if self.marker_corners_px.shape != (self.marker_ids.shape[0], 4, 2):
            raise ValueError(f"Detection {self.image}: marker corners {self.marker_corners_px.shape}")
        if self.ok and self.reason is not None:
            raise ValueError(f"Detection {self.image}: ok but reason {self.reason!r}")
        if not self.ok and self.reason is None:
            raise ValueError(f"Detection {self.image}: not ok needs a reason")
        if self.reason is not None and not isinstance(self.reason, Reason):
            raise ValueError(f"Detection {self.image}: reason must be a Reason, got {self.reason!r}")
        if n > 1 and np.any(np.diff(self.ids) <= 0):
            raise ValueError(f"Detection {self.image}: ids must be unique and ascending")

    def __eq__(self, other):
        if not isinstance(other, Detection):
            return NotImplemented
        return (self.image == other.image and self.sha256 == other.sha256 and self.ok == other.ok
                and self.reason == other.reason and self.image_size == other.image_size
                and self.count == other.count and np.array_equal(self.ids, other.ids)
                and np.array_equal(self.corners_px, other.corners_px)
                and np.array_equal(self.object_points_m, other.object_points_m)
                and np.array_equal(self.marker_ids, other.marker_ids)
                and np.array_equal(self.marker_corners_px, other.marker_corners_px)
                and self.sharpness == other.sharpness)

    __hash__ = None

    def replace(self, **kw) -> "Detection":
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(kw)
        return Detection(**d)

    @classmethod
    def failure(cls, image: str, reason: Reason, sha256: str = "", image_size=(0, 0), **kw) -> "Detection":
        return cls(image=image, sha256=sha256, ok=False, reason=reason, image_size=image_size,
                   corners_px=np.zeros((0, 2)), ids=np.zeros(0, np.int64),
                   object_points_m=np.zeros((0, 3)), count=0, **kw)

    def to_dict(self) -> dict:
        def r(a, nd=4):
            return np.round(a, nd).tolist()
        return {
            "image": self.image, "sha256": self.sha256, "ok": self.ok,
            "reason": None if self.reason is None else self.reason.as_dict(),
            "image_size": list(self.image_size), "count": self.count,
            "ids": self.ids.tolist(), "corners_px": self.corners_px.tolist(),
            "object_points_m": r(self.object_points_m, 9),
            "marker_ids": self.marker_ids.tolist(), "marker_corners_px": self.marker_corners_px.tolist(),
            "sharpness": self.sharpness,
        }

    @classmethod
    def from_dict(cls, d: dict, from_cache: bool = False) -> "Detection":
        return cls(image=d["image"], sha256=d.get("sha256", ""), ok=bool(d["ok"]),
                   reason=_reason_of(d.get("reason")),
                   image_size=tuple(d.get("image_size", (0, 0))),
                   corners_px=np.asarray(d.get("corners_px", []), np.float64).reshape(-1, 2),
                   ids=np.asarray(d.get("ids", []), np.int64).reshape(-1),
                   object_points_m=np.asarray(d.get("object_points_m", []), np.float64).reshape(-1, 3),
                   count=int(d.get("count", len(d.get("ids", [])))),
                   marker_ids=np.asarray(d.get("marker_ids", []), np.int64).reshape(-1),
                   marker_corners_px=np.asarray(d.get("marker_corners_px", []), np.float64).reshape(-1, 4, 2),
                   sharpness=d.get("sharpness"), from_cache=from_cache,
                   thumbnail_jpeg=_b64_bytes(d.get("thumbnail_jpeg_b64")))


def _fields_json(det: Detection) -> str:
    """`json.dumps(det.to_dict())` without its first key, "image": the text the cache entry and
    the detections file share, made once per Detection (kept on it; `replace` makes a new one)."""
    text = det.__dict__.get("_fields_json")
    if text is None:
        d = det.to_dict()
        del d["image"]
        text = json.dumps(d)
        object.__setattr__(det, "_fields_json", text)
    return text


def _reason_of(stored) -> Reason | None:
    """A stored reason: {code, detail}, or the free text of a schema-1 detections file."""
    if stored is None or isinstance(stored, (dict, Reason)):
        return Reason.from_dict(stored)
    return _legacy_reason(str(stored))


# Schema-1 texts by the words they begin with (what `summarize_reasons` used to count).
_LEGACY_HEADS = (("blurred", "blurred"), ("too few corners", "too-few-corners"),
                 ("corners collinear", "collinear"), ("empty file", "unreadable"),
                 ("not an image", "unreadable"), ("truncated", "unreadable"),
                 ("unreadable", "unreadable"), ("unusable image", "unreadable"))


def _legacy_reason(text: str) -> Reason:
    """The Reason this detector gives today for a schema-1 free-text reason (text kept as the
    detail; the later checks win, as they do in `detect_folder`: resolution, then overlay)."""
    if text.startswith("mixed resolutions"):
        return Reason("mixed-resolution", text)
    if "pure drawing colours" in text:
        return Reason("overlay", text)
    code = next((c for head, c in _LEGACY_HEADS if text.startswith(head)), "no-board")
    return Reason(code, text)


def _b64_bytes(text) -> bytes | None:
    import base64
    import binascii

    if not isinstance(text, str) or not text:
        return None
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, ValueError):
        return None


# --- pure core -------------------------------------------------------------------------------

THUMB_WIDTH = 230       # px, the report's thumbnail width
THUMB_QUALITY = 80      # JPEG quality: the report embeds it as it is (the corners drawn over it)


def thumbnail_of(image: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray | None:
    """The photo `width` px wide as 8-bit grey or BGR (area-averaged), as the report shows it:
    16-bit and float images scaled by their maximum, BGRA without its alpha. None for an empty
    or degenerate image."""
    import cv2

    img = image
    if img is None or img.size == 0 or img.ndim not in (2, 3):
        return None
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] != 3:
        return None
    h, w = img.shape[:2]
    s = width / float(w)
    size = (int(width), max(1, int(round(h * s))))
    while w >= 2 * width and w % 2 == 0 and h % 2 == 0:
        # 2x2 boxes first (OpenCV's fast integer-factor area path), then the area average to the
        # width: the same picture to within a few grey levels, at a third of the cost of one area
        # resize by a fractional factor (1.5 ms per 1280x720 photo).
        w, h = w // 2, h // 2
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def thumbnail_jpeg_of(image: np.ndarray, width: int = THUMB_WIDTH) -> bytes | None:
    """JPEG bytes of `thumbnail_of(image, width)`, or None."""
    import cv2

    try:
        small = thumbnail_of(image, width)
        if small is None:
            return None
        ok, buf = cv2.imencode(".jpg", small, [int(cv2.IMWRITE_JPEG_QUALITY), THUMB_QUALITY])
    except (cv2.error, ValueError, TypeError, OverflowError):
        return None   # a picture for the report must never cost an image its detection
    return buf.tobytes() if ok else None



def to_gray8(image: np.ndarray) -> np.ndarray:
    """8-bit single-channel view of an 8/16-bit (or float) grey, BGR or BGRA image."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        if img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(f"expected 1, 3 or 4 channels, got {img.shape[2]}", field="image")
    elif img.ndim != 2:
        raise InputError(f"expected a 2-D or 3-D image array, got shape {img.shape}", field="image")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        # Machine-vision cameras put 10-12 bit data in 16-bit files: shift by what the data uses,
        # not by 8, so a 12-bit image keeps its contrast (a linear scale, so corners do not move).
        # A high percentile rather than the maximum, so a few hot pixels do not darken the image.
        top = int(np.percentile(img[::4, ::4], 99.9)) if img.size else 0
        shift = max(0, top.bit_length() - 8)
        return np.minimum(img >> shift, 255).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        finite = img[np.isfinite(img)]
        top = float(finite.max()) if finite.size else 1.0
        scale = 255.0 if top <= 1.0 else 255.0 / top
        return np.clip(np.nan_to_num(img) * scale, 0, 255).astype(np.uint8)
    if np.issubdtype(img.dtype, np.integer):
        return np.clip(img, 0, 255).astype(np.uint8)
    raise InputError(f"unsupported pixel type {img.dtype}", field="image")


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian (a standard focus measure; low means blurred or featureless)."""
    import cv2

    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


@functools.lru_cache(maxsize=32)
def _detectors(board: BoardSpec, settings: DetectorSettings):
    """Build OpenCV detector objects once per process (they are reused for every image)."""
    import cv2

    aruco = cv2.aruco
    if board.type == "chessboard":
        return None
    params = aruco.DetectorParameters()
    params.cornerRefinementMethod = {"none": aruco.CORNER_REFINE_NONE, "subpix": aruco.CORNER_REFINE_SUBPIX,
                                     "contour": aruco.CORNER_REFINE_CONTOUR}[settings.marker_refinement]
    ob = build_board(board)
    if board.type == "charuco":
        return aruco.CharucoDetector(ob, aruco.CharucoParameters(), params, aruco.RefineParameters())
    d = ob if board.type == "aruco" else ob.getDictionary()
    return aruco.ArucoDetector(d, params, aruco.RefineParameters())


def _markers(mc, mi):
    if mi is None or len(mi) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 4, 2))
    ids = np.asarray(mi, np.int64).reshape(-1)
    corners = np.asarray(mc, np.float64).reshape(-1, 4, 2)
    order = np.argsort(ids, kind="stable")
    return ids[order], corners[order]


def _canonical_chessboard(grid: np.ndarray) -> np.ndarray:
    """Relabel a (rows, cols, 2) corner grid into the canonical order (module docstring)."""
    rows, cols = grid.shape[:2]
    cands = [grid, grid[::-1, ::-1]]
    d = np.array([1.0, -1.0]) / np.sqrt(2.0)
    if rows == cols:
        cands += [np.rot90(grid, 1, axes=(0, 1)), np.rot90(grid, 3, axes=(0, 1))]
        d = np.array([1.0, 0.0])

    def score(g):
        x = (g[:, 1:] - g[:, :-1]).reshape(-1, 2).mean(0)
        return float(x @ d) / (np.linalg.norm(x) + 1e-12)

    return max(cands, key=score)


def relabel_chessboard(det: "Detection", board: BoardSpec, S: np.ndarray) -> "Detection":
    """The detection read in the labelling turned by the board symmetry `S` (4x4, board frame;
    pipeline.images.board_pose.board_symmetries): the corner that had object point q gets the
    board id of `inv(S) q`, so that the pose `T_cam_board @ S` reprojects every corner onto its
    pixel.  Ids stay ascending (corners reordered)."""
    all_ids, all_pts = board.object_points()
    Sinv = np.linalg.inv(np.asarray(S, float))
    q = np.asarray(det.object_points_m, float) @ Sinv[:3, :3].T + Sinv[:3, 3]
    k = np.argmin(np.linalg.norm(q[:, None, :] - all_pts[None, :, :], axis=-1), axis=1)
    order = np.argsort(all_ids[k], kind="stable")
    return det.replace(ids=all_ids[k][order], corners_px=np.asarray(det.corners_px)[order],
                       object_points_m=all_pts[k][order])


def _detect_chessboard(gray, board: BoardSpec, settings: DetectorSettings):
    import cv2

    nx, ny = board.inner_corners
    found, corners = cv2.findChessboardCornersSB(gray, (nx, ny), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    how = "sb"
    if not found and settings.chessboard_fallback:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(gray, (nx, ny), flags=flags)
        how = "classic"
    if not found or corners is None:
        return None
    # cornerSubPix on top of either detector: on rendered views it halves the SB error (0.11 -> 0.04 px
    # mean). The window must stay inside one square: a fifth of the smallest corner spacing, 2..5 px.
    g = np.asarray(corners, np.float64).reshape(ny, nx, 2)
    spacing = min(np.linalg.norm(np.diff(g, axis=1), axis=2).min(), np.linalg.norm(np.diff(g, axis=0), axis=2).min())
    half = int(np.clip(0.2 * spacing, 2, 5))
    corners = cv2.cornerSubPix(gray, np.ascontiguousarray(corners, np.float32), (half, half), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001))
    grid = _canonical_chessboard(np.asarray(corners, np.float64).reshape(ny, nx, 2))
    return grid.reshape(-1, 2), how


def _overlay_mask(image: np.ndarray) -> np.ndarray | None:
    """Pixels of pure drawing colours (one channel near 255, the others low): what detection overlays
    such as drawDetectedMarkers and putText leave when burned into a saved frame."""
    if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
        return None
    c = image[:, :, :3].astype(np.int16)
    hi, lo = c.max(2), c.min(2)
    mid = c.sum(2) - hi - lo
    return (hi > 200) & (lo < 50) & (hi - mid > 150)


def detect_image(image: np.ndarray, board: BoardSpec, name: str = "",
                 settings: DetectorSettings | None = None, sha256: str = "") -> Detection:
    """Detect `board` in one image array (8/16-bit, grey/BGR/BGRA). Never raises for a bad view:
    a view without a usable board comes back with ok=False and the reason."""
    arr = np.asarray(image)
    if arr.size == 0:
        raise InputError(f"empty image array (shape {arr.shape})", field="image")
    return _detect(to_gray8(arr), lambda: arr, board, name, settings or DetectorSettings(), sha256)


def _detect(gray: np.ndarray, colour: Callable[[], np.ndarray | None], board: BoardSpec, name: str,
            settings: DetectorSettings, sha256: str) -> Detection:
    """Detection on the grey image; the colour image (fetched only for a failed view) serves the
    burned-in-overlay diagnosis and repair."""
    det = _detect_gray(gray, board, name, settings, sha256)
    if det.ok or board.type == "chessboard":
        return det
    image = colour()
    pure = None if image is None else _overlay_mask(image)
    frac = 0.0 if pure is None else float(pure.mean())
    if frac < 0.005:
        return det
    if settings.inpaint_overlays:
        import cv2

        c = image[:, :, :3]
        # Dilate the coloured strokes' anti-aliased edges too, then fill from the surroundings.
        mask = ((c.max(2).astype(np.int16) - c.min(2)) > 60).astype(np.uint8) * 255
        mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
        fixed = cv2.inpaint(gray, mask, 3, cv2.INPAINT_TELEA)
        again = _detect_gray(fixed, board, name, settings, sha256)
        if again.ok:
            return again
    return det.replace(reason=Reason("overlay", det.reason.detail).also(
        f"{100 * frac:.1f} % of the pixels are pure drawing colours: burned-in overlay? "
        "(try --inpaint-overlays)"))


def _detect_gray(gray: np.ndarray, board: BoardSpec, name: str, settings: DetectorSettings,
                 sha256: str) -> Detection:
    see = {"chessboard": _see_chessboard, "charuco": _see_charuco}.get(board.type, _see_markers)
    seen = see(gray, board, settings)
    ids, corners, obj = _in_id_order(seen, board)
    reason, sharp = _judge(gray, board, settings, obj, seen.note)
    h, w = gray.shape
    return Detection(image=name, sha256=sha256, ok=reason is None, reason=reason, image_size=(w, h),
                     corners_px=corners, ids=ids, object_points_m=obj, count=int(ids.size),
                     marker_ids=seen.markers[0], marker_corners_px=seen.markers[1], sharpness=sharp)


class _Seen(NamedTuple):
    """What one board detector returned, before ordering: corner ids and pixels; the markers
    (ids, corners); object points where only the detection knows them (a single marker of any
    id), else None for the board's own table; and a note saying why nothing matched."""

    ids: np.ndarray
    corners: np.ndarray
    markers: tuple[np.ndarray, np.ndarray]
    obj: np.ndarray | None = None
    note: str | None = None


def _nothing(markers=None, note: str | None = None) -> _Seen:
    markers = markers if markers is not None else (np.zeros(0, np.int64), np.zeros((0, 4, 2)))
    return _Seen(np.zeros(0, np.int64), np.zeros((0, 2)), markers, note=note)


def _see_chessboard(gray, board: BoardSpec, settings: DetectorSettings) -> _Seen:
    res = _detect_chessboard(gray, board, settings)
    if res is None:
        return _nothing()
    return _Seen(board.object_points()[0], res[0], _nothing().markers)


def _see_charuco(gray, board: BoardSpec, settings: DetectorSettings) -> _Seen:
    cc, ci, mc, mi = _detectors(board, settings).detectBoard(gray)
    markers = _markers(mc, mi)
    if ci is not None and len(ci) > 0:
        return _Seen(np.asarray(ci, np.int64).reshape(-1), np.asarray(cc, np.float64).reshape(-1, 2),
                     markers)
    return _nothing(markers, _charuco_hint(gray, board, settings, markers[0]) if markers[0].size else None)


def _see_markers(gray, board: BoardSpec, settings: DetectorSettings) -> _Seen:
    """ArUco grid or single marker: the four corners of every board marker seen."""
    det = _detectors(board, settings)
    mc, mi, rejected = det.detectMarkers(gray)
    if board.type == "aruco-grid" and settings.refine_grid and mi is not None and len(mi) > 0:
        mc, mi, rejected, _ = det.refineDetectedMarkers(gray, build_board(board), mc, mi, rejected)
    markers = _markers(mc, mi)
    mids, mcs = markers
    keep = _board_markers(board, mids)
    if np.any(keep):
        ids = (mids[keep][:, None] * 4 + np.arange(4)[None]).reshape(-1)
        obj = None
        if board.type == "aruco" and board.marker_id is None:
            obj = np.concatenate([marker_object_points(board, int(m)) for m in mids[keep]])
        return _Seen(ids, mcs[keep].reshape(-1, 2), markers, obj)
    if not mids.size:
        return _nothing(markers)
    what = f"id {board.marker_id}" if board.type == "aruco" else f"ids 0..{board.n_markers - 1}"
    return _nothing(markers, f"{mids.size} marker(s) seen but none with {what} (ids {_short(mids)})")


def _board_markers(board: BoardSpec, mids: np.ndarray) -> np.ndarray:
    """Keep-mask of the seen marker ids that belong to the board."""
    if board.type == "aruco-grid":
        keep = mids < board.n_markers
    elif board.marker_id is not None:
        keep = mids == board.marker_id
    else:
        keep = np.ones(mids.shape, bool)
    # A marker id seen twice cannot be on a rigid board once: drop every copy of it.
    uniq, counts = np.unique(mids[keep], return_counts=True)
    return keep & ~np.isin(mids, uniq[counts > 1])


def _in_id_order(seen: _Seen, board: BoardSpec):
    """(ids ascending, their pixels, their board-frame object points)."""
    if not seen.ids.size:
        return seen.ids, seen.corners, np.zeros((0, 3))
    order = np.argsort(seen.ids, kind="stable")
    ids, corners = seen.ids[order], seen.corners[order]
    if seen.obj is not None:
        return ids, corners, seen.obj[order]
    all_ids, all_pts = board.object_points()
    return ids, corners, all_pts[np.searchsorted(all_ids, ids)]


def _judge(gray, board: BoardSpec, settings: DetectorSettings, obj: np.ndarray,
           note: str | None) -> tuple[Reason | None, float | None]:
    """(why the view is unusable or None, the sharpness where it was measured: failures only)."""
    n, need = obj.shape[0], min_corners_for(board, settings)
    if n < need:
        sharp = sharpness(gray)
        if n == 0:
            reason = Reason("no-board", note or "no board")
        else:
            reason = Reason("too-few-corners", f"too few corners ({n} < {need})")
        if sharp < settings.blur_threshold:
            # One code, the whole sentence: blur is the cause the user can act on first.
            reason = Reason("blurred", f"blurred (variance of Laplacian {sharp:.1f} < "
                                       f"{settings.blur_threshold:g}): {reason.detail}")
        return reason, sharp
    if board.type == "charuco" and n >= 3 and _collinear(obj):
        return Reason("collinear", f"corners collinear ({n} corners on one line): no pose"), None
    return None, None


def _collinear(obj: np.ndarray) -> bool:
    c = obj[:, :2] - obj[:, :2].mean(0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s.size < 2 or s[1] < 1e-9)


def _short(ids, k=8) -> str:
    ids = [int(i) for i in ids]
    return ", ".join(map(str, ids[:k])) + (", ..." if len(ids) > k else "")


def _charuco_hint(gray, board: BoardSpec, settings: DetectorSettings, marker_ids) -> str:
    """Markers but no ChArUco corners: say whether the other pattern convention would match."""
    base = f"no board ({marker_ids.size} marker(s) but no ChArUco corners)"
    if marker_ids.size < 4:  # too few markers to interpolate any corner: nothing to suspect yet
        return base
    if marker_ids.max() >= board.n_markers:
        return base[:-1] + f"; marker ids up to {int(marker_ids.max())}, the board has {board.n_markers}: " \
                           "check squares_x/squares_y)"
    try:
        other = BoardSpec(**{**board.__dict__, "legacy_pattern": not board.legacy_pattern})
        cc, ci, _, _ = _detectors(other, settings).detectBoard(gray)
    except Exception:  # pragma: no cover - the hint must never break detection
        return base
    if ci is not None and len(ci) >= min_corners_for(board, settings):
        return base[:-1] + f"; with legacy_pattern: {str(other.legacy_pattern).lower()} {len(ci)} corners " \
                           "are found: set it in the board file)"
    return base[:-1] + "; check squares_x/squares_y and legacy_pattern)"


# --- files -----------------------------------------------------------------------------------

_SIGNATURES = {
    b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpeg", b"II*\x00": "tiff", b"MM\x00*": "tiff",
    b"BM": "bmp",
}


def _sniff(data: bytes) -> str | None:
    for sig, kind in _SIGNATURES.items():
        if data.startswith(sig):
            return kind
    return None


def _truncated(data: bytes, kind: str) -> bool:
    if kind == "png":
        return b"IEND" not in data[-64:]
    if kind == "jpeg":
        return b"\xff\xd9" not in data[-64:]
    return False


def _jpeg_size(data: bytes):
    """(width, height) from the first JPEG start-of-frame marker, or None."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + seg
    return None


def _tiff_size(data: bytes):
    """(width, height) from tags 256/257 of the first TIFF directory, or None."""
    end = "little" if data[:2] == b"II" else "big"
    u = lambda a, n: int.from_bytes(data[a:a + n], end)  # noqa: E731
    ifd = u(4, 4)
    if ifd + 2 > len(data):
        return None
    got = {}
    for k in range(min(u(ifd, 2), 4096)):
        e = ifd + 2 + 12 * k
        if e + 12 > len(data):
            break
        tag, typ = u(e, 2), u(e + 2, 2)
        if tag in (256, 257):
            got[tag] = u(e + 8, 2) if typ == 3 else u(e + 8, 4)
    return (got[256], got[257]) if len(got) == 2 else None


def header_size(data: bytes, kind: str):
    """(width, height) the file's header declares, read without decoding, or None if it says none."""
    if kind == "png":
        ok = len(data) >= 24 and data[12:16] == b"IHDR"
        return (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) if ok else None
    if kind == "bmp":
        if len(data) < 26:
            return None
        return (abs(int.from_bytes(data[18:22], "little", signed=True)),
                abs(int.from_bytes(data[22:26], "little", signed=True)))
    return _jpeg_size(data) if kind == "jpeg" else _tiff_size(data)


def _too_large(data: bytes, kind: str) -> Reason | None:
    """Reason `too-large` when the header declares more than MAX_IMAGE_PIXELS (before decoding:
    a 100000 x 100000 header in a 100-byte file would otherwise ask for 30 GB)."""
    size = header_size(data, kind)
    if size is None or size[0] * size[1] <= MAX_IMAGE_PIXELS:
        return None
    w, h = size
    return Reason("too-large", f"the {kind.upper()} header declares {w}x{h} pixels "
                               f"({w * h / 1e6:.0f} MP), over the limit of {MAX_IMAGE_PIXELS / 1e6:.0f} MP")


def decode_image(data: bytes, name: str = "", grey: bool = False):
    """(image array, None) or (None, Reason with code `unreadable`, or `too-large` when the header
    declares more than MAX_IMAGE_PIXELS) for the bytes of one file.

    Decoded as stored (bit depth kept, EXIF orientation not applied), so corners are in the
    sensor's own pixel grid, the one the intrinsics describe. `grey=True` lets the decoder produce
    the grey image directly (cheaper than decoding colour and converting)."""
    import cv2

    if len(data) == 0:
        return None, Reason("unreadable", "empty file (0 bytes)")
    kind = _sniff(data)
    if kind is None:
        return None, Reason("unreadable", "not an image (no PNG/JPEG/TIFF/BMP signature)")
    if _truncated(data, kind):
        return None, Reason("unreadable", f"truncated {kind.upper()} file (no end marker; {len(data)} bytes)")
    big = _too_large(data, kind)
    if big is not None:
        return None, big
    flags = (cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION) if grey \
        else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except (cv2.error, MemoryError):
        img = None
    if img is None or img.size == 0:
        return None, Reason("unreadable", f"unreadable {kind.upper()} file (corrupt; OpenCV cannot decode it)")
    return img, None


def _sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class KnownHash(NamedTuple):
    """A file's sha256 as a caller hashed it, with the size and modification time it had then
    (`known_hash`): detection takes the hash instead of computing it again while both still hold.
    `data`: the bytes that were hashed, kept by `known_hashes` within its memory budget so that
    detection in this process does not read the file a second time (never sent to a worker)."""

    sha256: str
    size: int
    mtime_ns: int
    data: bytes | None = None

    def matches(self, st: os.stat_result | None) -> bool:
        return st is not None and st.st_size == self.size and st.st_mtime_ns == self.mtime_ns


def known_hash(path: str | os.PathLike, keep: bool = False) -> "KnownHash | Reason":
    """The sha256 of a regular image file with the stat it was taken under, or the Reason the
    entry is no readable image file (never opened when it is not a regular file: a FIFO would
    block).  The stat is taken before the bytes are read and checked again after: a file that
    changed meanwhile is hashed again.  `keep`: the bytes read are kept in the KnownHash."""
    from pipeline.core.fileio import sha256_file

    why = entry_reason(path)
    if why is not None:
        return why
    try:
        if keep:
            return _read_and_hash(path)
        for _ in range(3):
            st = os.stat(path)
            sha = sha256_file(path)
            again = os.stat(path)
            if (again.st_size, again.st_mtime_ns) == (st.st_size, st.st_mtime_ns):
                return KnownHash(sha, st.st_size, st.st_mtime_ns)
        return KnownHash(sha, -1, -1)      # still changing: a hash that detection will not take
    except OSError as exc:
        return _unreadable(exc)


# Bytes `known_hashes` keeps in memory for detection (beyond it files are read again).
KEEP_BYTES = 128 << 20


def known_hashes(paths: Iterable[Path], keep_bytes: int = KEEP_BYTES) -> dict:
    """{file name: `known_hash`} of every path; the files' bytes are kept in the KnownHash while
    their total stays within `keep_bytes`, so that `detect_file` decodes them without reading
    the files again (it checks the size and modification time first)."""
    out, left = {}, keep_bytes
    for p in paths:
        k = out[p.name] = known_hash(p, keep=left > 0)
        if isinstance(k, KnownHash) and k.data is not None:
            left -= len(k.data)
            if left < 0:       # over the budget with this one: keep the hash only
                out[p.name] = k._replace(data=None)
    return out


def _read_and_hash(path) -> "KnownHash | Reason":
    """known_hash reading the whole file once: its bytes, their hash and the stat of the open
    file, checked again after the read."""
    for _ in range(3):
        data, why, st = _read_file(path)
        if data is None:
            return why
        again = os.stat(path)
        if (again.st_size, again.st_mtime_ns) == (st.st_size, st.st_mtime_ns):
            return KnownHash(_sha256_hex(data), st.st_size, st.st_mtime_ns, data)
    return KnownHash(_sha256_hex(data), -1, -1)      # still changing: detection reads it again


_HASHER: dict = {}


def _hasher():
    """One hashing thread per process (keyed by pid: a forked child must not reuse its parent's
    executor, whose thread does not exist in the child)."""
    from pipeline.core.background import Worker

    pid = os.getpid()
    ex = _HASHER.get(pid)
    if ex is None:
        _HASHER.clear()
        ex = _HASHER[pid] = Worker("handeye-sha256")
    return ex


def detect_file(path: str | os.PathLike, board: BoardSpec, settings: DetectorSettings | None = None,
                data: bytes | None = None, known: "KnownHash | None" = None) -> Detection:
    """Read, hash, decode and detect one file; failures come back as reasons, never exceptions.
    `known`: the file's sha256 as the caller hashed it, taken instead of hashing again when the
    file read here still has the size and modification time it had then; with the bytes it
    hashed (`known_hashes`), those are decoded instead of reading the file again while the file
    still has that size and modification time."""
    p = Path(path)
    st = None
    if data is None and known is not None and known.data is not None:
        try:
            st = os.stat(p)
        except OSError:
            st = None
        if known.matches(st):           # the bytes it hashed are still the file's: not read again
            data = known.data
        else:
            st = None
    if data is None:
        data, why, st = _read_file(p)
        if data is None:
            return Detection.failure(p.name, why)
    sha = known.sha256 if known is not None and known.matches(st) else None
    # Hash on a helper thread while the image decodes: both release the GIL, so the hash costs no
    # wall time when a core is free (it is ~5 % of the per-image work on 1 MB PNGs otherwise).
    pending = None
    if sha is None:
        pending = _hasher().submit(_sha256_hex, data) if len(data) > (1 << 16) else None
        sha = _sha256_hex(data) if pending is None else None
    # Colour decode + cvtColor, as a user's own OpenCV code would do: the decoder's direct grey
    # output differs by one grey level in a third of the pixels and moves marginal corners.
    img, why = decode_image(data, p.name)
    if pending is not None:
        sha = pending.result()
    if img is None:
        return Detection.failure(p.name, why, sha256=sha)
    import cv2

    h, w = img.shape[:2]

    try:
        det = _detect(to_gray8(img), lambda: img, board, p.name, settings or DetectorSettings(), sha)
    except InputError as exc:
        det = Detection.failure(p.name, Reason("unreadable", f"unusable image ({exc})"), sha256=sha,
                                image_size=(w, h))
    except cv2.error as exc:  # one odd image must not end a run over a thousand
        msg = str(exc).strip().splitlines()[-1][:160]
        det = Detection.failure(p.name, Reason("no-board", f"OpenCV failed on this image ({msg})"),
                                sha256=sha, image_size=(w, h))
    # The report's thumbnail from the pixels decoded here: decoding every photo a second time
    # for a 230 px picture was most of the report's time.
    thumb = thumbnail_jpeg_of(img)
    if thumb is not None:
        # Set on the Detection built just above (no one else holds it yet): building it a second
        # time with `replace` would copy and check every array again for a field outside equality.
        object.__setattr__(det, "thumbnail_jpeg", thumb)
    return det


def _unreadable(exc: OSError) -> Reason:
    return Reason("unreadable", f"unreadable file ({exc.strerror or exc})")


_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"))


def _not_a_file(mode: int) -> Reason | None:
    if stat.S_ISREG(mode):
        return None
    what = next((w for test, w in _KINDS if test(mode)), "not a regular file")
    return Reason("not-a-file", f"{what}, not an image file")


def entry_reason(path: str | os.PathLike) -> Reason | None:
    """Why a folder entry with an image's name cannot be read as one (a dangling or looping link,
    a folder, a FIFO, a device, a file over MAX_IMAGE_BYTES), or None for a regular file.  Only
    stat calls: never opens the entry (a FIFO would block)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        if p.is_symlink():
            if exc.errno == errno.ELOOP:
                return Reason("not-a-file", "a symbolic link loop")
            try:
                target = os.readlink(p)
            except OSError:
                target = "?"
            return Reason("not-a-file", f"a dangling symbolic link (to '{target}')")
        return _unreadable(exc)
    return _not_a_file(st.st_mode) or _over_size(st.st_size)


def _over_size(size: int) -> Reason | None:
    if size <= MAX_IMAGE_BYTES:
        return None
    return Reason("too-large", f"{size / 2**20:.0f} MiB, over the limit of "
                               f"{MAX_IMAGE_BYTES / 2**20:.0f} MiB for one image file")


def read_file_bytes(path: str | os.PathLike) -> tuple[bytes | None, Reason | None]:
    """(the bytes of one image file, None), or (None, Reason) for an entry that is no regular file
    or is too large, or an OS error.  Opened without blocking (a FIFO is refused, not waited on)."""
    data, why, _ = _read_file(path)
    return data, why


def _read_file(path: str | os.PathLike):
    """read_file_bytes, and the stat of the open file the bytes came from (None on failure)."""
    p = Path(path)
    why = entry_reason(p)
    if why is not None:
        return None, why, None
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        return None, entry_reason(p) or _unreadable(exc), None
    try:
        st = os.fstat(fd)           # the entry may have been swapped since the stat above
        why = _not_a_file(st.st_mode) or _over_size(st.st_size)
        if why is not None:
            return None, why, None
        with os.fdopen(fd, "rb", closefd=False) as fh:
            return fh.read(), None, st
    except OSError as exc:
        return None, _unreadable(exc), None
    finally:
        os.close(fd)


def read_image(path: str | os.PathLike, grey: bool = False):
    """(image array, None) or (None, Reason) for one file: read_file_bytes, then decode_image."""
    data, why = read_file_bytes(path)
    return (None, why) if data is None else decode_image(data, Path(path).name, grey=grey)


def list_images(folder: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """(entries with an image's extension, other non-hidden files), each sorted by name.

    The first list holds every entry named like an image, also those that are no regular file (a
    folder `x.png`, a FIFO, a dangling or looping link): detection gives each its Reason
    (`entry_reason`) instead of letting it vanish.  Only names and stat calls: nothing is opened."""
    f = Path(folder)
    if not f.exists():
        raise InputError("folder not found (expected a folder of images)", path=str(f))
    if not f.is_dir():
        raise InputError("not a folder (expected a folder of images)", path=str(f))
    images, others = [], []
    try:
        entries = sorted(f.iterdir(), key=lambda q: q.name)
    except OSError as exc:
        raise InputError(f"cannot list the folder ({exc.strerror or exc})", path=str(f)) from None
    for p in entries:
        if p.name.startswith("."):
            continue
        if p.suffix.lower() in IMAGE_EXTENSIONS:
            images.append(p)
        elif p.is_file():
            others.append(p)
    return images, others


# --- cache -----------------------------------------------------------------------------------

def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "handeye" / "detect"


def _settings_key(board: BoardSpec, settings: DetectorSettings) -> str:
    import cv2

    blob = json.dumps({"board": board_key(board), "settings": settings.to_dict(), "cv2": cv2.__version__,
                       "cache": CACHE_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


class _Cache:
    """Content-addressed detection cache plus a stat index (path, size, mtime) -> sha256, so a rerun
    neither decodes nor re-hashes unchanged files. Entries are written as results arrive."""

    def __init__(self, root: Path | None, board: BoardSpec, settings: DetectorSettings):
        self.root = root
        self.key = _settings_key(board, settings) if root is not None else ""
        self.hits = 0
        # A cache folder with no stat index yet (a new work folder) has nothing to look up.
        self.empty = root is None or not (root / "paths").is_dir()

    def _idx_path(self, path: Path, resolved: str | None = None) -> Path:
        h = hashlib.sha1((resolved or str(path.resolve())).encode()).hexdigest()
        return self.root / "paths" / h[:2] / f"{h}.json"

    def _entry_path(self, sha: str) -> Path:
        return self.root / "entries" / self.key / sha[:2] / f"{sha}.json"

    def lookup(self, path: Path, st: os.stat_result) -> Detection | None:
        if self.root is None or self.empty:
            return None
        try:
            idx = json.loads(self._idx_path(path).read_text())
            if idx["size"] != st.st_size or idx["mtime_ns"] != st.st_mtime_ns:
                return None
            d = json.loads(self._entry_path(idx["sha256"]).read_text())
        except (OSError, ValueError, KeyError):
            return None
        d["image"] = path.name
        try:
            det = Detection.from_dict(d, from_cache=True)
        except (ValueError, KeyError, TypeError):
            return None
        self.hits += 1
        return det

    def store(self, path: Path, st: os.stat_result | None, det: Detection) -> None:
        if self.root is None or not det.sha256 or st is None:
            return
        try:
            # content-addressed: the name ("image") comes from the file being looked up
            text = '{"image": "", ' + _fields_json(det)[1:-1]
            if det.thumbnail_jpeg:
                import base64

                text += ', "thumbnail_jpeg_b64": "' + base64.b64encode(det.thumbnail_jpeg).decode("ascii") + '"'
            write_text_atomic(self._entry_path(det.sha256), text + "}", fsync=False)
            resolved = str(path.resolve())
            write_text_atomic(self._idx_path(path, resolved), fsync=False, text=json.dumps(
                {"path": resolved, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                 "sha256": det.sha256}))
        except OSError:  # a read-only or full cache must not stop detection
            pass




# --- pool ------------------------------------------------------------------------------------

def _init_worker():
    import cv2

    # One OpenCV thread per process: the pool already fills the cores, nested threads only contend.
    cv2.setNumThreads(1)


def _work(job):
    path, board, settings, known = job
    return detect_file(path, board, settings, known=known)


_POOLS: dict = {}
POOL_START_S = 0.6  # typical cost of starting the forkserver and its workers on 2 loaded cores
POOL_RESTART_S = 0.15  # workers forked from a forkserver this process already runs (~0.06-0.1 s)


def _pool_start_estimate() -> float:
    """Seconds a new pool is expected to take to start: less when this process's forkserver (which
    outlives a dropped pool) is already running, so only the workers are forked.  A forkserver can
    only run once its module was imported, so none is asked for without that import."""
    forkserver = sys.modules.get("multiprocessing.forkserver")
    pid = getattr(getattr(forkserver, "_forkserver", None), "_forkserver_pid", None)
    if pid is not None:
        try:
            os.kill(pid, 0)      # still there
            return POOL_RESTART_S
        except OSError:
            pass
    return POOL_START_S


def _get_pool(nworkers: int):
    """A process pool kept for the life of this process (later calls reuse the started workers).

    Workers come from a forkserver that imported cv2 but never ran OpenCV code: forking a parent
    whose OpenCV thread pool has run deadlocks the child, and spawning re-imports everything for
    every worker. Where forkserver does not exist the platform default is used.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    pool = _POOLS.get(nworkers)
    if pool is not None:
        return pool
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cv2", "numpy", "pipeline.images.detect"])
    else:  # pragma: no cover - Windows
        ctx = mp.get_context("spawn")
    pool = ProcessPoolExecutor(nworkers, mp_context=ctx, initializer=_init_worker)
    if not _POOLS:
        import atexit

        # Shut the kept pools down before the interpreter tears its modules down; left to the
        # executor's own weakref callback they die noisily ("Exception ignored in ...").
        atexit.register(_drop_all_pools)
    _POOLS[nworkers] = pool
    return pool


def _drop_all_pools() -> None:
    for n in list(_POOLS):
        _drop_pool(n)


def _drop_pool(nworkers: int) -> None:
    pool = _POOLS.pop(nworkers, None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def usable_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@dataclass
class FolderStats:
    """What detect_folder did (filled in when passed as `stats=`)."""

    images: int = 0
    from_cache: int = 0
    computed: int = 0
    workers: int = 0
    others: list = field(default_factory=list)


def detect_folder(folder: str | os.PathLike, board: BoardSpec, workers: int | None = None,
                  cache_dir: str | os.PathLike | None | bool = None, progress: bool = True,
                  settings: DetectorSettings | None = None,
                  on_result: Callable[[Detection], None] | None = None,
                  stats: FolderStats | None = None,
                  known: dict[str, KnownHash] | None = None) -> list[Detection]:
    """Detect the board in every image of `folder` (png, jpg, jpeg, tif, tiff, bmp; not recursive).

    workers: processes (None: all cores; 1: in this process). cache_dir: None -> the user cache
    (`$XDG_CACHE_HOME/handeye/detect`), False -> no cache. Results are cached as they arrive (an
    interrupted run keeps its work), returned sorted by file name; files that are not images get a
    reason, and images whose size differs from the folder's most common size are marked unusable.
    Raises InputError only for a missing folder; an empty folder returns [].  known: {file name:
    KnownHash} for files the caller hashed already (`known_hash`), so they are not hashed again.

    The pool's workers start from a forkserver (Linux) and stay alive for later calls; as with any
    multiprocessing start method other than fork, a script calling this with workers > 1 needs the
    `if __name__ == "__main__":` guard.
    """
    board = load_board(board) if not isinstance(board, BoardSpec) else board
    settings = settings or DetectorSettings()
    stats = stats if stats is not None else FolderStats()
    images, others = list_images(folder)
    stats.images, stats.others = len(images), [p.name for p in others]
    cache = _Cache(_cache_root(cache_dir), board, settings)
    results, todo = _from_cache(images, cache)
    stats.from_cache = cache.hits

    nworkers = max(1, int(workers) if workers else usable_cores())
    sink = _Collector(cache, results, stats, on_result, _progress_bar(progress, len(todo)),
                      threaded=cache.root is not None and len(todo) > 1)
    job = functools.partial(_job, board=board, settings=settings, known=known or {})
    try:
        if workers is None and nworkers > 1 and nworkers not in _POOLS and len(todo) > 1:
            nworkers, todo = _first_then_choose(todo, job, sink, nworkers)
        stats.workers = (min(nworkers, len(todo)) if len(todo) > 1 else 1) if stats.computed + len(todo) else 0
        if nworkers == 1 or len(todo) < 2:
            for p, st in todo:
                sink.done(p, st, _work(job(p)))
        else:
            _run_pool(todo, job, sink, nworkers)
    finally:
        sink.close()
    sink.check()

    # Files without an image extension (pose logs, notes) are listed in stats.others, not here.
    out = [results[p.name] for p in images if p.name in results]
    out = mark_mixed_resolutions(out)
    return sorted(out, key=lambda d: d.image)


def _cache_root(cache_dir) -> Path | None:
    """detect_folder's `cache_dir` as a folder: False -> None (no cache), None/True -> the user cache."""
    if cache_dir is False:
        return None
    return Path(cache_dir) if cache_dir not in (None, True) else default_cache_dir()


def _from_cache(images: Sequence[Path], cache: "_Cache"):
    """({name: Detection} of the cache hits and the files that cannot be stat'ed, [(path, stat)]
    of the files still to detect)."""
    results: dict[str, Detection] = {}
    todo: list[tuple[Path, os.stat_result | None]] = []
    for p in images:
        why = entry_reason(p)
        try:
            st = None if why is not None else p.stat()
        except OSError as exc:
            why = _unreadable(exc)
        if why is not None:
            results[p.name] = Detection.failure(p.name, why)
            continue
        hit = cache.lookup(p, st)
        if hit is not None:
            results[p.name] = hit
        else:
            todo.append((p, st))
    return results, todo


class _Collector:
    """Where every computed detection goes: the cache, the results, the counts, the caller's
    callback and the progress bar.  Cache entries are written on a helper thread while detection
    goes on when `threaded` (file writes release the GIL); `close` waits for every one."""

    def __init__(self, cache: "_Cache", results: dict, stats: FolderStats, on_result, bar,
                 threaded: bool):
        self.cache, self.results, self.stats, self.on_result, self.bar = cache, results, stats, on_result, bar
        self.writer, self.stores = None, []
        if threaded:
            from pipeline.core.background import Worker

            self.writer = Worker("handeye-cache")

    def done(self, p: Path, st, det: Detection) -> None:
        # A file that changed while it was read would poison the cache: only store a stable one.
        try:
            st2 = p.stat()
            stable = st is not None and st2.st_size == st.st_size and st2.st_mtime_ns == st.st_mtime_ns
        except OSError:
            stable = False
        if stable:
            if self.writer is None:
                self.cache.store(p, st, det)
            else:
                self.stores.append(self.writer.submit(self.cache.store, p, st, det))
        self.results[p.name] = det
        self.stats.computed += 1
        if self.on_result is not None:
            self.on_result(det)
        self.bar.advance()

    def close(self) -> None:
        self.bar.close()
        if self.writer is not None:
            self.writer.shutdown(wait=True)

    def check(self) -> None:
        for f in self.stores:
            f.result()   # store swallows OSError; anything else is a bug to see


def _job(p: Path, board: BoardSpec, settings: DetectorSettings, known: dict) -> tuple:
    """What `_work` needs to detect one file (picklable: it goes to the pool's workers)."""
    return str(p), board, settings, known.get(p.name)


def _for_worker(job: tuple) -> tuple:
    """A job without the kept file bytes: a worker reads the file itself (cheaper than sending it)."""
    known = job[3]
    return job if known is None or known.data is None else job[:3] + (known._replace(data=None),)


def _first_then_choose(todo, job: Callable[[Path], tuple], sink: _Collector, nworkers: int):
    """Automatic choice of workers: (workers, the files still to do).  Starting the workers costs
    ~POOL_START_S once per process (less from a forkserver already running:
    `_pool_start_estimate`); the first two images are detected here, and the pool is started only
    when the rest would finish sooner with it, at the wall time the quicker of the two took (the
    first pays once for what every later image reuses: the detector's construction, the decoder's
    set-up, OpenCV's thread pool; on 1280x720 PNGs about twice a later image's time)."""
    per_image = float("inf")
    for p, st in todo[:2]:
        t0 = time.perf_counter()
        sink.done(p, st, _work(job(p)))
        per_image = min(per_image, time.perf_counter() - t0)
    rest = todo[2:]
    if len(rest) * per_image * (1.0 - 1.0 / nworkers) < _pool_start_estimate():
        nworkers = 1
    return nworkers, rest


def _run_pool(todo, job: Callable[[Path], tuple], sink: _Collector, nworkers: int):
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    ex = _get_pool(nworkers)
    futs = {ex.submit(_work, _for_worker(job(p))): (p, st) for p, st in todo}
    try:
        for fut in as_completed(futs):
            p, st = futs[fut]
            sink.done(p, st, fut.result())
    except BaseException as exc:
        for f in futs:
            f.cancel()
        if isinstance(exc, (BrokenProcessPool, KeyboardInterrupt)):
            _drop_pool(nworkers)  # a broken or interrupted pool is not reused
        raise


class _NoBar:
    def advance(self):
        pass

    def close(self):
        pass


class _RichBar:
    def __init__(self, total):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        self.p = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                          TimeRemainingColumn(), console=Console(stderr=True), transient=True)
        self.p.start()
        self.t = self.p.add_task("detecting", total=total)

    def advance(self):
        self.p.advance(self.t)

    def close(self):
        self.p.stop()


def _progress_bar(progress: bool, total: int):
    if not progress or total == 0:
        return _NoBar()
    return _RichBar(total)


def mark_mixed_resolutions(dets: Sequence[Detection]) -> list[Detection]:
    """Views whose size differs from the most common decoded size become unusable (one camera, one
    resolution: intrinsics cannot mix them)."""
    from collections import Counter

    sizes = Counter(d.image_size for d in dets if d.image_size != (0, 0))
    if len(sizes) <= 1:
        return list(dets)
    (major, _), = sizes.most_common(1)
    out = []
    for d in dets:
        if d.image_size not in ((0, 0), major):
            why = Reason("mixed-resolution", f"mixed resolutions: {d.image_size[0]}x{d.image_size[1]}, "
                                             f"most images are {major[0]}x{major[1]}")
            d = d.replace(ok=False, reason=why if d.ok else why.also(d.reason.detail))
        out.append(d)
    return out


# --- when nothing is found -------------------------------------------------------------------

def dictionary_hint(image_paths: Iterable[str | os.PathLike], board: BoardSpec, max_images: int = 3) -> str | None:
    """Try every predefined dictionary on a few readable images; say which one the markers are from.

    For a chessboard, try the neighbouring square counts instead (inner corners given as squares is
    the usual slip). None when nothing else matches either.
    """
    import cv2

    grays = []
    for p in image_paths:
        img, why = read_image(p)
        if img is not None:
            try:
                grays.append(to_gray8(img))
            except InputError:
                continue
        if len(grays) >= max_images:
            break
    if not grays:
        return None
    if board.type == "chessboard":
        for dx, dy in ((1, 1), (-1, -1), (1, 0), (0, 1), (-1, 0), (0, -1)):
            nx, ny = board.squares_x + dx - 1, board.squares_y + dy - 1
            if min(nx, ny) < 2:
                continue
            if any(cv2.findChessboardCornersSB(g, (nx, ny))[0] for g in grays[:2]):
                return (f"a chessboard with {nx}x{ny} inner corners is visible: set squares_x: {nx + 1}, "
                        f"squares_y: {ny + 1} (squares, not inner corners)")
        return None
    params = cv2.aruco.DetectorParameters()

    def seen(dictionary):
        det = cv2.aruco.ArucoDetector(dictionary, params)
        n, top = 0, -1
        for g in grays:
            _, ids, _ = det.detectMarkers(g)
            if ids is not None and len(ids):
                n += len(ids)
                top = max(top, int(np.max(ids)))
        return n, top

    own, _ = seen(get_dictionary(board.dictionary))
    best = []
    for k, name in enumerate(PREDEFINED_DICTIONARIES):
        n, top = seen(get_dictionary(name))
        if n:
            best.append((n, -k, name, top))
    if not best:
        return None
    # Nested dictionaries (DICT_4X4_50 within DICT_4X4_1000) tie: the first listed is the smallest.
    n, _, name, top = max(best)
    if own >= n:  # the board's own dictionary sees the markers: the problem is elsewhere
        return None
    said = board.dictionary if canonical_dictionary_name(board.dictionary) else Path(board.dictionary).name
    return (f"{n} markers of {name} (ids up to {top}) found in {len(grays)} image(s), {own} of the board's "
            f"{said}: set dictionary: {name}")


def summarize_reasons(dets: Sequence[Detection]) -> dict[str, int]:
    """{reason code: how many views}, most frequent first (the usable views are not counted)."""
    return count_reasons(d.reason for d in dets)


def require_usable(dets: Sequence[Detection], board: BoardSpec, folder: str | os.PathLike | None = None) -> list[Detection]:
    """The usable detections, or DetectionError saying why there are none (with a dictionary hint)."""
    good = [d for d in dets if d.ok]
    if good:
        return good
    where = f"{folder}: " if folder is not None else ""
    if not dets:
        raise DetectionError(f"{where}no image files (expected {', '.join(e[1:] for e in IMAGE_EXTENSIONS)})")
    # Counted by code; the first view of each code says it in words.
    first = {}
    for d in dets:
        first.setdefault(d.reason.code, d)
    reasons = "; ".join(f"{k} x{v} (e.g. {first[k].image}: {first[k].reason.detail})"
                        for k, v in summarize_reasons(dets).items())
    msg = f"{where}no usable board view in {len(dets)} file(s) ({describe_board(board)}): {reasons}"
    if folder is not None:
        paths = [Path(folder) / d.image for d in dets if d.image_size != (0, 0)]
        hint = dictionary_hint(paths, board)
        if hint:
            msg += f". Hint: {hint}"
    raise DetectionError(msg)


# --- detections file -------------------------------------------------------------------------

def write_detections(path: str | os.PathLike, detections: Sequence[Detection], board: BoardSpec,
                     settings: DetectorSettings | None = None, source: str | None = None,
                     fsync: bool = True) -> None:
    """Write a readable JSON detections file atomically (one image per line inside `images`);
    `fsync=False` for a stage product in the work folder (pipeline.run.cache: only the result
    and the report are fsynced)."""
    import cv2

    settings = settings or DetectorSettings()
    head = {"schema": SCHEMA, "kind": "handeye-detections", "board": board_to_dict(board),
            "detector": settings.to_dict(), "opencv": cv2.__version__, "source": source,
            "units": {"corners_px": "pixels (origin: centre of the top-left pixel)",
                      "object_points_m": "metres, board frame (origin top-left, x along the first row, "
                                         "y down, z into the board)"},
            "summary": {"images": len(detections), "usable": sum(d.ok for d in detections),
                        "reasons": summarize_reasons(detections)}}
    lines = json.dumps(head, indent=1)[:-2] + ',\n "images": [\n'
    lines += ",\n".join('  {"image": ' + json.dumps(d.image) + ", " + _fields_json(d)[1:]
                         for d in detections)
    lines += "\n ]\n}\n"
    p = Path(path)
    write_text_atomic(p, lines, fsync=fsync)


THUMBNAILS_KIND = "handeye-thumbnails"


def write_thumbnails(path: str | os.PathLike, detections: Sequence[Detection]) -> int:
    """Write the detections' thumbnails (JPEG, base64, by image name) as one JSON file atomically;
    returns how many were written (the file is written even when none were)."""
    import base64

    images = {d.image: base64.b64encode(d.thumbnail_jpeg).decode("ascii")
              for d in detections if d.thumbnail_jpeg}
    doc = {"kind": THUMBNAILS_KIND, "schema": SCHEMA, "width_px": THUMB_WIDTH, "format": "jpeg",
           "images": images}
    write_text_atomic(Path(path), json.dumps(doc), fsync=False)
    return len(images)


def read_detections(path: str | os.PathLike, with_board: bool = False):
    """The detections of a file written by write_detections (and the BoardSpec when with_board)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("detections file not found", path=str(p)) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not a JSON detections file ({exc})", path=str(p)) from None
    if not isinstance(data, dict) or data.get("kind") != "handeye-detections" or "images" not in data:
        raise InputError("not a handeye detections file (expected kind: handeye-detections)", path=str(p))
    if data.get("schema") not in (1, SCHEMA):   # 1: reasons as free text, read into Reasons
        raise InputError(f"schema {data.get('schema')!r} (expected {SCHEMA})", path=str(p), field="schema")
    dets = []
    for i, d in enumerate(data["images"]):
        try:
            dets.append(Detection.from_dict(d))
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(f"image entry {i} is malformed ({exc})", path=str(p), field="images") from None
    if with_board:
        return dets, load_board(data["board"], base_dir=p.parent)
    return dets


# --- overlays --------------------------------------------------------------------------------

def draw_overlay(image: np.ndarray, det: Detection) -> np.ndarray:
    """A BGR copy of the image with the markers, the corners (id labels) and the verdict drawn."""
    import cv2

    g = to_gray8(image)
    out = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    scale = max(1.0, max(out.shape[:2]) / 1000.0)
    for mid, mc in zip(det.marker_ids, det.marker_corners_px):
        cv2.polylines(out, [np.round(mc).astype(np.int32)], True, (255, 128, 0), max(1, int(scale)))
    for k, (i, c) in enumerate(zip(det.ids, det.corners_px)):
        col = (0, 0, 255) if k == 0 else (0, 200, 0)
        cv2.circle(out, (int(round(c[0])), int(round(c[1]))), int(3 * scale), col, -1)
        if det.count <= 60 or k % 4 == 0:
            cv2.putText(out, str(int(i)), (int(c[0]) + 4, int(c[1]) - 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35 * scale, (0, 0, 255), 1, cv2.LINE_AA)
    text = f"{det.count} corners" if det.ok else str(det.reason)[:90]
    cv2.putText(out, text, (10, int(24 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                (0, 200, 0) if det.ok else (0, 0, 255), max(1, int(scale)), cv2.LINE_AA)
    return out
