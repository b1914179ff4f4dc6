"""The detection cache: one entry per image content (sha256 of the file bytes) and detector
configuration, plus a stat index (resolved path, size in bytes, mtime in ns) -> sha256, so a rerun
neither decodes nor hashes an unchanged file again.

An entry is the detections-file row of `pipeline.images.detection.fields_json` (pixels and board
metres as there) with the report's thumbnail (JPEG, base64); its folder name hashes the board,
the settings, OpenCV's version and CACHE_VERSION, so any of them changing recomputes.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from pathlib import Path

import cv2

from pipeline.core.fileio import write_text_atomic
from pipeline.images.board import BoardSpec, board_key
from pipeline.images.detection import Detection, DetectorSettings, fields_json

# Part of the cache key: entries of an older version are recomputed, never read (2: Reason form).
CACHE_VERSION = 2


def default_cache_dir() -> Path:
    """The user's detection cache: `$XDG_CACHE_HOME/handeye/detect` (~/.cache without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "handeye" / "detect"


def _settings_key(board: BoardSpec, settings: DetectorSettings) -> str:
    blob = json.dumps({"board": board_key(board), "settings": settings.to_dict(), "cv2": cv2.__version__,
                       "cache": CACHE_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


class DetectionCache:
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
            text = '{"image": "", ' + fields_json(det)[1:-1]
            if det.thumbnail_jpeg:
                text += ', "thumbnail_jpeg_b64": "' + base64.b64encode(det.thumbnail_jpeg).decode("ascii") + '"'
            write_text_atomic(self._entry_path(det.sha256), text + "}", fsync=False)
            resolved = str(path.resolve())
            write_text_atomic(self._idx_path(path, resolved), fsync=False, text=json.dumps(
                {"path": resolved, "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                 "sha256": det.sha256}))
        except OSError:  # a read-only or full cache must not stop detection
            pass
