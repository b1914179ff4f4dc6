"""When nothing is found: why no view of a folder is usable, in one message (`require_usable`),
with a hint when another dictionary or chessboard size matches (`dictionary_hint`).

Counts are of views by their Reason code (pipeline.core.reasons); images are read as
pipeline.images.imagefile reads them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from pipeline.core.errors import DetectionError, InputError
from pipeline.core.reasons import count_reasons
from pipeline.images.board import (PREDEFINED_DICTIONARIES, BoardSpec, canonical_dictionary_name,
                                   describe_board, get_dictionary)
from pipeline.images.detect import to_gray8
from pipeline.images.detection import Detection
from pipeline.images.imagefile import IMAGE_EXTENSIONS, read_image


def dictionary_hint(image_paths: Iterable[str | os.PathLike], board: BoardSpec, max_images: int = 3) -> str | None:
    """Try every predefined dictionary on a few readable images; say which one the markers are from.

    For a chessboard, try the neighbouring square counts instead (inner corners given as squares is
    the usual slip). None when nothing else matches either.
    """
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
