"""The detections file (`detections.json`, kind handeye-detections) and the thumbnails file
(kind handeye-thumbnails): readable JSON, one image per line, written atomically.

Units and frames as in pipeline.images.detection (the file says them in its `units` block):
`corners_px` in pixels (origin: centre of the top-left pixel), `object_points_m` in metres in the
board frame.  Thumbnails are JPEGs THUMB_WIDTH px wide, base64, by image name.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import Sequence

import cv2

from pipeline.core.errors import InputError
from pipeline.core.fileio import write_text_atomic
from pipeline.core.reasons import count_reasons
from pipeline.images.board import BoardSpec, board_to_dict, load_board
from pipeline.images.detection import THUMB_WIDTH, Detection, DetectorSettings, fields_json

# 2: `reason` is {code, detail}.
SCHEMA = 2
THUMBNAILS_KIND = "handeye-thumbnails"


def write_detections(path: str | os.PathLike, detections: Sequence[Detection], board: BoardSpec,
                     settings: DetectorSettings | None = None, source: str | None = None,
                     fsync: bool = True) -> None:
    """Write a readable JSON detections file atomically (one image per line inside `images`);
    `fsync=False` for a stage product in the work folder (pipeline.run.cache: only the result
    and the report are fsynced)."""
    settings = settings or DetectorSettings()
    head = {"schema": SCHEMA, "kind": "handeye-detections", "board": board_to_dict(board),
            "detector": settings.to_dict(), "opencv": cv2.__version__, "source": source,
            "units": {"corners_px": "pixels (origin: centre of the top-left pixel)",
                      "object_points_m": "metres, board frame (origin top-left, x along the first row, "
                                         "y down, z into the board)"},
            "summary": {"images": len(detections), "usable": sum(d.ok for d in detections),
                        "reasons": count_reasons(d.reason for d in detections)}}
    lines = json.dumps(head, indent=1)[:-2] + ',\n "images": [\n'
    lines += ",\n".join('  {"image": ' + json.dumps(d.image) + ", " + fields_json(d)[1:]
                         for d in detections)
    lines += "\n ]\n}\n"
    p = Path(path)
    write_text_atomic(p, lines, fsync=fsync)


def write_thumbnails(path: str | os.PathLike, detections: Sequence[Detection]) -> int:
    """Write the detections' thumbnails (JPEG, base64, by image name) as one JSON file atomically;
    returns how many were written (the file is written even when none were)."""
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
    if data.get("schema") != SCHEMA:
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
