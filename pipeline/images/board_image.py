"""The printable board: an image of the pattern at a known scale (`board_image`) and a PNG that
carries it (`write_board_image`: pHYs so a viewer prints at scale, the board spec in a tEXt chunk,
and a JSON sidecar with the physical size).

Units: metres for the pattern and page, pixels for the image, `px_per_m` / dpi for the scale.
The pattern is drawn in the board frame of pipeline.images.board (origin top-left, x right, y down).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.fileio import write_bytes_atomic
from pipeline.images.board import BoardSpec, board_to_dict, build_board, describe_board, is_finite_number


def board_image(spec: BoardSpec, dpi: float | None = 300.0, px_per_m: float | None = None,
                margin_m: float = 0.01):
    """Render the board for printing at a known scale.

    Returns (image uint8 grey (h, w), info dict with px_per_m, dpi, the pattern and page size in
    metres and pixels).  Either `dpi` or `px_per_m` sets the scale (px_per_m wins when both given).
    """
    if px_per_m is None:
        if dpi is None or not is_finite_number(dpi) or dpi <= 0:
            raise InputError("expected a positive dots-per-inch", field="dpi")
        px_per_m = dpi / 0.0254
    if not is_finite_number(px_per_m) or px_per_m <= 0:
        raise InputError("expected a positive pixels-per-metre", field="px_per_m")
    if not is_finite_number(margin_m) or margin_m < 0:
        raise InputError("expected a margin >= 0 in metres", field="margin_m")
    w_m, h_m = spec.size_m
    w_px, h_px = int(round(w_m * px_per_m)), int(round(h_m * px_per_m))
    m_px = int(round(margin_m * px_per_m))
    if max(w_px, h_px) > 40000:
        raise InputError(f"the image would be {w_px}x{h_px} px: lower the resolution", field="dpi")
    if min(w_px, h_px) < 8:
        raise InputError(f"the pattern would be only {w_px}x{h_px} px: raise the resolution", field="dpi")
    ob = build_board(spec)
    if spec.type == "chessboard":
        sq = spec.square_length_m * px_per_m
        ys, xs = np.mgrid[0:h_px, 0:w_px]
        cell = (np.minimum((xs / sq).astype(int), spec.squares_x - 1)
                + np.minimum((ys / sq).astype(int), spec.squares_y - 1))
        pat = np.where(cell % 2 == 0, 0, 255).astype(np.uint8)  # top-left square black
    elif spec.type == "aruco":
        pat = cv2.aruco.generateImageMarker(ob, spec.marker_id or 0, w_px, borderBits=1)
    else:
        pat = ob.generateImage((w_px, h_px), marginSize=0, borderBits=1)
    img = np.full((h_px + 2 * m_px, w_px + 2 * m_px), 255, np.uint8)
    img[m_px:m_px + pat.shape[0], m_px:m_px + pat.shape[1]] = pat
    info = {
        "board": describe_board(spec),
        "px_per_m": float(px_per_m),
        "dpi": float(px_per_m * 0.0254),
        "pattern_size_m": [float(w_m), float(h_m)],
        "pattern_size_px": [w_px, h_px],
        "page_size_m": [float(img.shape[1] / px_per_m), float(img.shape[0] / px_per_m)],
        "page_size_px": [int(img.shape[1]), int(img.shape[0])],
        "margin_m": float(margin_m),
    }
    if spec.square_length_m is not None:
        info["square_px"] = float(spec.square_length_m * px_per_m)
    if spec.marker_length_m is not None:
        info["marker_px"] = float(spec.marker_length_m * px_per_m)
    return img, info


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_with_metadata(img, px_per_m: float, text: Mapping[str, str]) -> bytes:
    """PNG bytes with a pHYs chunk (so a viewer prints at scale) and tEXt chunks after IHDR."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    raw = buf.tobytes()
    ihdr_end = 8 + 8 + 13 + 4  # signature + IHDR (length, type, 13 data bytes, crc)
    ppm = int(round(px_per_m))
    extra = _png_chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1))
    for k, v in text.items():
        extra += _png_chunk(b"tEXt", k.encode("latin-1") + b"\0" + str(v).encode("latin-1", "replace"))
    return raw[:ihdr_end] + extra + raw[ihdr_end:]


def write_board_image(path: str | os.PathLike, spec: BoardSpec, dpi: float | None = 300.0,
                      px_per_m: float | None = None, margin_m: float = 0.01) -> dict:
    """Write the printable board (PNG with scale metadata; other extensions via cv2.imwrite) and a
    `<path>.json` sidecar with the physical size. Returns the info dict."""
    img, info = board_image(spec, dpi=dpi, px_per_m=px_per_m, margin_m=margin_m)
    p = Path(path)
    text = {
        "Title": "handeye calibration board",
        "Description": (f"{info['board']}; print at {info['dpi']:.1f} dpi: pattern "
                        f"{info['pattern_size_m'][0] * 1e3:.1f} x {info['pattern_size_m'][1] * 1e3:.1f} mm, "
                        f"page {info['page_size_m'][0] * 1e3:.1f} x {info['page_size_m'][1] * 1e3:.1f} mm"),
        "handeye:board": json.dumps(board_to_dict(spec), sort_keys=True),
    }
    if p.suffix.lower() == ".png":
        data = png_with_metadata(img, info["px_per_m"], text)
    else:
        ok, buf = cv2.imencode(p.suffix or ".png", img)
        if not ok:
            raise InputError("cannot encode an image with this extension (use .png)", path=str(p))
        data = buf.tobytes()
    write_bytes_atomic(p, data)
    info["description"] = text["Description"]
    write_bytes_atomic(Path(str(p) + ".json"), (json.dumps({"board": board_to_dict(spec), **info},
                                                      indent=2) + "\n").encode())
    return info
