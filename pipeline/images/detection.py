"""The detection record: `Detection` (one image's board observation), the `DetectorSettings` that
produced it, and operations on records (chessboard relabelling, the mixed-resolution check).

Units and frames: `corners_px` in pixels of the full-resolution image (OpenCV convention: the centre
of the top-left pixel is (0, 0), x right, y down); `object_points_m` in metres in the board frame of
`pipeline.images.board` (origin top-left, x along the first row, y down, z into the board; see
docs/conventions.md).  Corner ids are the board's ids (see docs/boards.md): ChArUco corner ids,
`marker_id * 4 + corner` for ArUco, and the row-major inner-corner index for a chessboard.

Every unusable view carries a `Reason` (pipeline.core.reasons): one code, and the whole sentence
with its figures as the detail.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections import Counter
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.reasons import Reason
from pipeline.images.board import BoardSpec

THUMB_WIDTH = 230       # px, the report's thumbnail width
THUMB_QUALITY = 80      # JPEG quality: the report embeds it as it is (the corners drawn over it)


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
                   reason=Reason.from_dict(d.get("reason")),
                   image_size=tuple(d.get("image_size", (0, 0))),
                   corners_px=np.asarray(d.get("corners_px", []), np.float64).reshape(-1, 2),
                   ids=np.asarray(d.get("ids", []), np.int64).reshape(-1),
                   object_points_m=np.asarray(d.get("object_points_m", []), np.float64).reshape(-1, 3),
                   count=int(d.get("count", len(d.get("ids", [])))),
                   marker_ids=np.asarray(d.get("marker_ids", []), np.int64).reshape(-1),
                   marker_corners_px=np.asarray(d.get("marker_corners_px", []), np.float64).reshape(-1, 4, 2),
                   sharpness=d.get("sharpness"), from_cache=from_cache,
                   thumbnail_jpeg=_b64_bytes(d.get("thumbnail_jpeg_b64")))


def fields_json(det: Detection) -> str:
    """`json.dumps(det.to_dict())` without its first key, "image": the text the cache entry
    (pipeline.images.detect_cache) and the detections file (pipeline.images.detections_file)
    share, made once per Detection (kept on it; `replace` makes a new one)."""
    text = det.__dict__.get("_fields_json")
    if text is None:
        d = det.to_dict()
        del d["image"]
        text = json.dumps(d)
        object.__setattr__(det, "_fields_json", text)
    return text


def _b64_bytes(text) -> bytes | None:
    if not isinstance(text, str) or not text:
        return None
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, ValueError):
        return None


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


def mark_mixed_resolutions(dets: Sequence[Detection]) -> list[Detection]:
    """Views whose size differs from the most common decoded size become unusable (one camera, one
    resolution: intrinsics cannot mix them)."""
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

