"""Board detection, the pure core: an image array in, a `Detection` (pipeline.images.detection) out.

Units and frames: `corners_px` in pixels of the full-resolution image (OpenCV convention: the centre
of the top-left pixel is (0, 0), x right, y down); `object_points_m` in metres in the board frame of
`pipeline.images.board` (see docs/conventions.md and docs/boards.md for the corner ids).

Chessboard orientation.  A chessboard's corner grid is symmetric under a 180-degree turn (and under
90-degree turns when it is square), so the detector alone cannot tell corner 0 from the last corner;
OpenCV may return either order.  We enforce one canonical order per image: among the symmetric
relabelings, the one whose board x axis (corner 0 -> corner 1, averaged over the grid) points most
along the image direction (1, -1)/sqrt(2), i.e. right and/or up in the image (for a square grid:
along (1, 0), i.e. to the right).  For a board held roughly upright this puts corner 0 at the
top-left (x to the right) or bottom-left (x up).  The rule is only the starting guess: it cannot
follow a camera that rolls past 90 deg between views, so pipeline.associate.ambiguity chooses each
view's labelling from the robot motion (the board-pose stage offers every turned labelling as a
candidate pose), and `pipeline.images.detection.relabel_chessboard` turns a detection's labels to
the chosen one.

ArUco marker corners are left unrefined by default (OpenCV's default): that reproduces OpenCV's
tutorial gold corners (max 1.0 px) and gave the lowest homography residual of none/subpix on the
tutorial grid photo (0.79 vs 0.94 px; contour 0.50), while subpix is better on clean rendered views
(0.19 vs 0.66 px mean): `DetectorSettings(marker_refinement=...)` chooses.  ChArUco and chessboard
corners are always sub-pixel refined (CharucoDetector, cornerSubPix).

The files around it: pipeline.images.imagefile reads and decodes them, pipeline.images.detect_folder
runs this over a folder (process pool, cache), pipeline.images.detections_file writes the results.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import cv2
import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.reasons import Reason
from pipeline.images.board import BoardSpec, build_board, marker_object_points
from pipeline.images.detection import THUMB_QUALITY, THUMB_WIDTH, Detection, DetectorSettings, min_corners_for



def thumbnail_of(image: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray | None:
    """The photo `width` px wide as 8-bit grey or BGR (area-averaged), as the report shows it:
    16-bit and float images scaled by their maximum, BGRA without its alpha. None for an empty
    or degenerate image."""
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
        # 2x2 boxes first (OpenCV's integer-factor area path), then the area average to the width:
        # the thumbnails kept in caches and work folders were made this way.
        w, h = w // 2, h // 2
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def thumbnail_jpeg_of(image: np.ndarray, width: int = THUMB_WIDTH) -> bytes | None:
    """JPEG bytes of `thumbnail_of(image, width)`, or None."""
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
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


@functools.lru_cache(maxsize=32)
def _detectors(board: BoardSpec, settings: DetectorSettings):
    """Build OpenCV detector objects once per process (they are reused for every image)."""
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



def _detect_chessboard(gray, board: BoardSpec, settings: DetectorSettings):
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


# --- overlays --------------------------------------------------------------------------------

def draw_overlay(image: np.ndarray, det: Detection) -> np.ndarray:
    """A BGR copy of the image with the markers, the corners (id labels) and the verdict drawn."""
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
