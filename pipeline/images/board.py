"""Calibration boards: the YAML spec, the OpenCV board object and object points (the printable
image is pipeline.images.board_image).

Frame (OpenCV >= 4.6 board frame, the project's `board` frame, docs/conventions.md): origin at the
top-left corner of the board's pattern, x along the first row, y down the board, z into the board
(so a board seen from the front has z pointing away from the camera).  Units: metres.  The board
YAML keys are described in docs/boards.md.

Corner ids, the key every later stage uses to match image points with object points:
- charuco: OpenCV's ChArUco corner id, row-major over the (squares_x-1) x (squares_y-1) inner corners;
  corner k sits at ((k % (sx-1) + 1) * square, (k // (sx-1) + 1) * square, 0).
- chessboard: the same row-major inner-corner index over (squares_x-1) x (squares_y-1) corners, and the
  same frame as ChArUco (origin at the outer top-left corner of the squares, not at the first inner
  corner): corner k at ((k % (sx-1) + 1) * square, (k // (sx-1) + 1) * square, 0).  `squares_x`/`squares_y` count squares, as for
  ChArUco (inner corners are one fewer each way).
- aruco-grid: `marker_id * 4 + c`, c = 0..3 the marker's corners clockwise from its top-left; the grid
  has squares_x x squares_y markers, marker ids 0.. row-major, marker (row r, col c) has its top-left
  corner at (c * (marker + separation), r * (marker + separation), 0).
- aruco (single marker): `marker_id * 4 + c`, the marker's own frame with its top-left corner at the
  origin: (0,0,0), (L,0,0), (L,L,0), (0,L,0).

A custom dictionary is an OpenCV FileStorage YAML (`nmarkers`, `markersize`, `marker_<i>` bit strings,
optional `maxCorrectionBits`), as in OpenCV's aruco tutorial `tutorial_dict.yml`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np
import yaml

from pipeline.core.errors import InputError

BOARD_TYPES = ("charuco", "aruco-grid", "chessboard", "aruco")

# OpenCV's predefined dictionaries by the names users write (OpenCV accepts both AprilTag spellings;
# we keep the lower-case family suffix as canonical and map the upper-case one onto it).
PREDEFINED_DICTIONARIES = (
    "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
    "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
    "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
    "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12",
)
_CANONICAL_DICT = {name.upper(): name for name in PREDEFINED_DICTIONARIES}

_FIELDS = ("type", "dictionary", "squares_x", "squares_y", "square_length_m", "marker_length_m",
           "marker_separation_m", "legacy_pattern", "marker_id")


def _bad(field: str, expected: str, got):
    raise InputError(f"expected {expected}, got {got!r}", field=field)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_finite_number(v) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def canonical_dictionary_name(name: str) -> str | None:
    """`dict_apriltag_36H11` -> `DICT_APRILTAG_36h11`; None when it is not a predefined name."""
    key = name.strip().upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    return _CANONICAL_DICT.get(key)


@dataclass(frozen=True)
class BoardSpec:
    """One calibration target. Lengths in metres; see the module docstring for frames and ids.

    `dictionary` is a predefined OpenCV name (`DICT_6X6_250`) or the path of a custom dictionary YAML
    (made absolute by `load_board`). For `aruco-grid`, `squares_x`/`squares_y` count markers.
    """

    type: str
    dictionary: str | None = None
    squares_x: int = 1
    squares_y: int = 1
    square_length_m: float | None = None
    marker_length_m: float | None = None
    marker_separation_m: float | None = None
    legacy_pattern: bool = False
    marker_id: int | None = None

    def __post_init__(self):
        if self.type not in BOARD_TYPES:
            _bad("type", "one of " + ", ".join(BOARD_TYPES), self.type)
        self._check_dictionary()
        self._check_counts()
        self._check_lengths()
        if not isinstance(self.legacy_pattern, bool):
            _bad("legacy_pattern", "true or false", self.legacy_pattern)
        if self.marker_id is not None:
            if self.type != "aruco":
                _bad("marker_id", "no marker_id except for a single 'aruco' marker", self.marker_id)
            if not _is_int(self.marker_id) or self.marker_id < 0:
                _bad("marker_id", "a non-negative integer", self.marker_id)

    def _check_dictionary(self):
        """None for a chessboard; else a predefined name (stored canonically) or a dictionary file."""
        if self.type == "chessboard":
            if self.dictionary is not None:
                _bad("dictionary", "no dictionary for a plain chessboard", self.dictionary)
            return
        if not isinstance(self.dictionary, str) or not self.dictionary.strip():
            _bad("dictionary", "an OpenCV dictionary name such as DICT_6X6_250, or the path of "
                 "a custom dictionary YAML", self.dictionary)
        canon = canonical_dictionary_name(self.dictionary)
        if canon is not None:
            object.__setattr__(self, "dictionary", canon)
        elif not self.dictionary.lower().endswith((".yml", ".yaml", ".json", ".xml")):
            _bad("dictionary", "a predefined name (" + ", ".join(PREDEFINED_DICTIONARIES[:4])
                 + ", ...) or a .yml/.yaml custom dictionary file", self.dictionary)

    def _check_counts(self):
        t = self.type
        for f in ("squares_x", "squares_y"):
            v = getattr(self, f)
            if not _is_int(v):
                _bad(f, "an integer", v)
            least = {"charuco": 2, "chessboard": 3, "aruco-grid": 1, "aruco": 1}[t]
            if v < least:
                what = "markers" if t == "aruco-grid" else "squares"
                _bad(f, f"at least {least} {what} (for a {t} board, squares count squares, inner "
                     "corners are one fewer)" if t in ("chessboard", "charuco") else
                     f"at least {least} {what}", v)
        if t in ("charuco", "chessboard") and self.squares_x * self.squares_y < (6 if t == "charuco" else 9):
            _bad("squares_x", "a board with more squares", self.squares_x)

    def _check_lengths(self):
        """Positive lengths in metres where the type needs them (stored as float)."""
        t = self.type
        self._length("square_length_m", t in ("charuco", "chessboard"))
        self._length("marker_length_m", t in ("charuco", "aruco-grid", "aruco"))
        if self.marker_separation_m is not None and is_finite_number(self.marker_separation_m) \
                and self.marker_separation_m == 0 and t == "aruco-grid":
            _bad("marker_separation_m", "a positive separation in metres", 0)
        self._length("marker_separation_m", t == "aruco-grid")
        if t == "charuco" and self.marker_length_m >= self.square_length_m:
            _bad("marker_length_m", f"less than square_length_m = {self.square_length_m}",
                 self.marker_length_m)

    def _length(self, f: str, required: bool):
        v = getattr(self, f)
        if v is None:
            if required:
                _bad(f, f"a length in metres for a {self.type} board", v)
            return
        if not is_finite_number(v) or v <= 0:
            _bad(f, "a positive length in metres", v)
        if v > 2.0:
            _bad(f, "a length in metres (this looks like millimetres: divide by 1000)", v)
        object.__setattr__(self, f, float(v))

    # --- derived geometry -------------------------------------------------------------------
    @property
    def inner_corners(self) -> tuple[int, int]:
        """(columns, rows) of chessboard / ChArUco inner corners."""
        return self.squares_x - 1, self.squares_y - 1

    @property
    def n_markers(self) -> int:
        if self.type == "charuco":
            return (self.squares_x * self.squares_y) // 2
        if self.type == "aruco-grid":
            return self.squares_x * self.squares_y
        return 1 if self.type == "aruco" else 0

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the printed pattern (without margin), metres."""
        if self.type in ("charuco", "chessboard"):
            return self.squares_x * self.square_length_m, self.squares_y * self.square_length_m
        if self.type == "aruco-grid":
            pitch_l, sep = self.marker_length_m, self.marker_separation_m
            return (self.squares_x * pitch_l + (self.squares_x - 1) * sep,
                    self.squares_y * pitch_l + (self.squares_y - 1) * sep)
        return self.marker_length_m, self.marker_length_m

    @property
    def max_points(self) -> int:
        """How many corner ids the board has."""
        if self.type in ("charuco", "chessboard"):
            nx, ny = self.inner_corners
            return nx * ny
        return 4 * self.n_markers

    def object_points(self):
        """(ids (N,) int64, points (N,3) float64) of every corner id of the board, board frame, m."""
        ids, pts = _object_points(self)
        return ids.copy(), pts.copy()


@functools.lru_cache(maxsize=64)
def _object_points(spec: BoardSpec):
    ids, pts = _compute_object_points(spec)
    ids.setflags(write=False)
    pts.setflags(write=False)
    return ids, pts


def _compute_object_points(spec: BoardSpec):
    t = spec.type
    if t in ("charuco", "chessboard"):
        nx, ny = spec.inner_corners
        ids = np.arange(nx * ny, dtype=np.int64)
        off = 1.0  # inner corners start one square in from the board's top-left corner
        pts = np.zeros((nx * ny, 3))
        pts[:, 0] = (ids % nx + off) * spec.square_length_m
        pts[:, 1] = (ids // nx + off) * spec.square_length_m
        return ids, pts
    L = spec.marker_length_m
    local = np.array([[0, 0, 0], [L, 0, 0], [L, L, 0], [0, L, 0]], dtype=np.float64)
    if t == "aruco":
        mid = spec.marker_id if spec.marker_id is not None else 0
        return np.arange(4, dtype=np.int64) + 4 * mid, local.copy()
    pitch = L + spec.marker_separation_m
    m = np.arange(spec.n_markers)
    origin = np.stack([(m % spec.squares_x) * pitch, (m // spec.squares_x) * pitch, 0 * m], 1)
    pts = (origin[:, None, :] + local[None]).reshape(-1, 3)
    return np.arange(4 * spec.n_markers, dtype=np.int64), pts


def marker_object_points(spec: BoardSpec, marker_id: int):
    """(4,3) object points of one marker's corners, board frame (single marker: its own frame)."""
    L = spec.marker_length_m
    local = np.array([[0, 0, 0], [L, 0, 0], [L, L, 0], [0, L, 0]], dtype=np.float64)
    if spec.type == "aruco":
        return local
    if spec.type == "aruco-grid":
        pitch = L + spec.marker_separation_m
        return local + [(marker_id % spec.squares_x) * pitch, (marker_id // spec.squares_x) * pitch, 0]
    raise ValueError(f"marker_object_points is for marker boards, not {spec.type}")


# --- YAML / mapping ---------------------------------------------------------------------------

def load_board(path_or_mapping, *, base_dir: str | os.PathLike | None = None) -> BoardSpec:
    """Read a board YAML file or an already-parsed mapping into a validated `BoardSpec` (the keys
    are described in docs/boards.md).

    A custom dictionary path is resolved against the board file's folder (or `base_dir` for a
    mapping) and must exist and parse; a predefined name must be one OpenCV knows.
    """
    src = None
    if isinstance(path_or_mapping, Mapping):
        data = dict(path_or_mapping)
        here = Path(base_dir) if base_dir is not None else Path.cwd()
    elif isinstance(path_or_mapping, BoardSpec):
        return path_or_mapping
    else:
        src = Path(path_or_mapping)
        if not src.is_file():
            raise InputError("board file not found (expected a board YAML)", path=str(src))
        try:
            data = yaml.safe_load(src.read_text(encoding="utf-8"))
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            line = getattr(getattr(exc, "problem_mark", None), "line", None)
            raise InputError(f"not valid YAML ({exc.__class__.__name__})", path=str(src),
                             line=None if line is None else line + 1) from None
        if not isinstance(data, Mapping):
            raise InputError("expected a mapping with type, dictionary, squares_x, ...", path=str(src))
        data = dict(data)
        here = src.parent
    if "board" in data and isinstance(data["board"], Mapping) and "type" not in data:
        data = dict(data["board"])  # tolerate a file that nests the board under `board:`
    unknown = sorted(set(data) - set(_FIELDS))
    if unknown:
        raise InputError(f"unknown key(s) {', '.join(map(str, unknown))}; expected some of "
                         + ", ".join(_FIELDS), path=None if src is None else str(src), field=str(unknown[0]))
    if "type" not in data:
        raise InputError("missing; expected one of " + ", ".join(BOARD_TYPES),
                         path=None if src is None else str(src), field="type")
    d = data.get("dictionary")
    if isinstance(d, str) and canonical_dictionary_name(d) is None:
        p = Path(os.path.expanduser(d))
        if not p.is_absolute():
            p = here / p
        data["dictionary"] = str(p.resolve())
    try:
        spec = BoardSpec(**data)
    except InputError as exc:
        if src is None:
            raise
        raise InputError(str(exc).split(": ", 1)[-1] if exc.field else str(exc), path=str(src),
                         field=exc.field) from None
    except TypeError as exc:  # pragma: no cover - unknown keys are caught above
        raise InputError(str(exc), path=None if src is None else str(src)) from None
    build_board(spec)  # the dictionary must exist and the board must fit in it
    return spec


def board_to_dict(spec: BoardSpec) -> dict:
    """The board YAML mapping (None fields left out), suitable for `load_board` and result files."""
    out = {}
    for f in _FIELDS:
        v = getattr(spec, f)
        if v is None or (f in ("squares_x", "squares_y") and spec.type == "aruco"):
            continue
        if f == "legacy_pattern" and spec.type != "charuco":
            continue
        out[f] = v
    return out


def board_key(spec: BoardSpec) -> str:
    """A stable hash of the board, including a custom dictionary file's content (cache keys)."""
    d = board_to_dict(spec)
    if spec.dictionary is not None and canonical_dictionary_name(spec.dictionary) is None:
        try:
            d["dictionary_sha256"] = hashlib.sha256(Path(spec.dictionary).read_bytes()).hexdigest()
        except OSError:
            d["dictionary_sha256"] = None
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def describe_board(spec: BoardSpec) -> str:
    """One line for status output: `charuco 7x5 squares, 30 mm / 22 mm, DICT_4X4_50`."""
    dname = None if spec.dictionary is None else (
        spec.dictionary if canonical_dictionary_name(spec.dictionary) else Path(spec.dictionary).name)
    if spec.type == "charuco":
        s = (f"charuco {spec.squares_x}x{spec.squares_y} squares, {spec.square_length_m * 1e3:g} mm / "
             f"{spec.marker_length_m * 1e3:g} mm markers, {dname}")
        return s + (", legacy pattern" if spec.legacy_pattern else "")
    if spec.type == "chessboard":
        nx, ny = spec.inner_corners
        return (f"chessboard {spec.squares_x}x{spec.squares_y} squares ({nx}x{ny} inner corners), "
                f"{spec.square_length_m * 1e3:g} mm")
    if spec.type == "aruco-grid":
        return (f"aruco grid {spec.squares_x}x{spec.squares_y} markers, {spec.marker_length_m * 1e3:g} mm "
                f"markers, {spec.marker_separation_m * 1e3:g} mm apart, {dname}")
    mid = "any id" if spec.marker_id is None else f"id {spec.marker_id}"
    return f"single aruco marker ({mid}), {spec.marker_length_m * 1e3:g} mm, {dname}"


# --- OpenCV objects ---------------------------------------------------------------------------

def read_custom_dictionary(path: str | os.PathLike):
    """An OpenCV `cv2.aruco.Dictionary` from a FileStorage YAML (tutorial_dict.yml form)."""
    p = Path(path)
    if not p.is_file():
        raise InputError("custom dictionary file not found (expected an OpenCV dictionary YAML "
                         "with nmarkers, markersize, marker_0, ...)", path=str(p), field="dictionary")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except cv2.error:
        ok = False
    if not ok:
        raise InputError("cannot be read by OpenCV FileStorage (expected a %YAML:1.0 dictionary)",
                         path=str(p), field="dictionary")
    d = cv2.aruco.Dictionary()
    try:
        good = d.readDictionary(fs.root())
    except cv2.error:
        good = False
    finally:
        fs.release()
    if not good or d.bytesList is None or d.bytesList.shape[0] == 0:
        raise InputError("not an OpenCV dictionary (expected nmarkers, markersize and marker_<i> "
                         "bit strings)", path=str(p), field="dictionary")
    return d


@functools.lru_cache(maxsize=64)
def get_dictionary(name: str):
    """The `cv2.aruco.Dictionary` for a predefined name or a custom dictionary path (cached)."""
    canon = canonical_dictionary_name(name)
    if canon is not None:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, canon))
    return read_custom_dictionary(name)


def dictionary_size(spec_or_name) -> int:
    name = spec_or_name.dictionary if isinstance(spec_or_name, BoardSpec) else spec_or_name
    return int(get_dictionary(name).bytesList.shape[0])


@functools.lru_cache(maxsize=64)
def build_board(spec: BoardSpec):
    """The OpenCV object: `CharucoBoard`, `GridBoard`, a `Dictionary` (single marker) or, for a
    chessboard, the pattern size `(columns, rows)` of inner corners that findChessboardCornersSB takes.
    """
    if spec.type == "chessboard":
        return spec.inner_corners
    d = get_dictionary(spec.dictionary)
    size = int(d.bytesList.shape[0])
    need = spec.n_markers if spec.type != "aruco" else (spec.marker_id or 0) + 1
    if need > size:
        field = "marker_id" if spec.type == "aruco" else "squares_x"
        raise InputError(f"the board needs {need} markers but dictionary {Path(spec.dictionary).name} "
                         f"has {size}", field=field)
    if spec.type == "charuco":
        b = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_length_m,
                                   spec.marker_length_m, d)
        b.setLegacyPattern(spec.legacy_pattern)
        return b
    if spec.type == "aruco-grid":
        return cv2.aruco.GridBoard((spec.squares_x, spec.squares_y), spec.marker_length_m,
                                   spec.marker_separation_m, d)
    return d
