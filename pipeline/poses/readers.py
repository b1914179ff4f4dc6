"""Pose files in, `PoseSeries` out: robot `T_base_tcp` and camera `T_cam_board` samples.

Frames and units (docs/conventions.md): a robot series holds `T_base_tcp` (maps TCP coordinates
into the base frame), a camera series `T_cam_board` (the board's pose in the camera, as PnP gives
it); float64 (n, 4, 4), metres, radians.  Times `t_s` are seconds on the file's own clock.  Every
other form (millimetres, rotation vectors, labelled quaternions, Euler angles with a stated order,
inverted poses) exists only in the files and is converted once here; `PoseSeries.form` records what
was read and what was *assumed* (units guessed from magnitudes, rotation form taken from column
names, direction taken from the default), so the convention check (pipeline/poses/conventions.py)
can try the alternatives the file leaves open (`form["units_candidates"]`,
`form["rotation_candidates"]`).

Formats (docs/pose-formats.md; an example of each in fixtures/poses/): CSV with a header (any of
`timestamp|t|time|stamp`, `image`, `x,y,z`, then `rx,ry,rz`, `qx,qy,qz,qw`, `roll,pitch,yaw`,
vendor `a,b,c` (KUKA) / `w,p,r` (FANUC) / `q1..q4` (ABB), or 16 matrix entries `m00..m33` /
`r11..r44`), the ur_rtde recording (`timestamp,actual_TCP_pose_0..5`, capture sessions add
`host_time`), TUM lines (`t tx ty tz qx qy qz qw`), headerless rows of 6 (x y z rx ry rz), 7
(x y z qx qy qz qw), 12 or 16 numbers, stacked 4x4 text matrices (RoboDK style), the Tabb
`robot_cali.txt` form (a count line, then N 4x4 matrices), `p[x, y, z, rx, ry, rz]` lines,
JSON/YAML lists of 4x4 matrices, of records, or of [robot, camera] pairs (moveit_calibration's
pose_samples.json), `.npz` with rvec/tvec or 4x4 arrays, and a folder of one-pose files
(pose_000.txt ..., boardpose_000.npz ...).

Every malformed input ends in `InputError` naming the file, the line or field, and what was
expected; no other exception escapes a reader (fuzzed in tests/test_poses_io.py; the bad files in
fixtures/bad/ each list the message they give).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import InputError

KINDS = ("robot", "camera")
CANONICAL = {"robot": "T_base_tcp", "camera": "T_cam_board"}
INVERSE_NAME = {"robot": "T_tcp_base", "camera": "T_board_cam"}
UNITS = {"m": 1.0, "mm": 1e-3}

# Median translation norm (file units) above which a file is taken to be in millimetres: a robot's
# reach and a board's distance are 0.05-5 m, i.e. 50-5000 mm.  Between the two limits the guess is
# weak and says so.
_MM_ABOVE = 20.0
_M_BELOW = 5.0
# Rotation drift (Frobenius |R^T R - I|) repaired silently below the first figure (files with six
# decimals sit near 1e-6), repaired with a warning below the second, rejected above it.
_DRIFT_SILENT = 1e-4
_DRIFT_REPAIR = 5e-2
_QUAT_SILENT = 1e-4
_QUAT_REPAIR = 1e-2
# Magnitudes no pose file means (file units): a translation beyond a kilometre in millimetres, or a
# rotation angle beyond 1e4 (degrees or radians) is a corrupt field, and float precision would turn
# it into an arbitrary pose without an error.
_POS_LIMIT = 1e6
# Resource bounds, checked before parsing.  A text pose log of 128 MiB is about 45 minutes of a
# 500 Hz controller at 100 bytes a row, and takes minutes to read (about 1 MB/s on one loaded
# core); a JSON or YAML pose list (held whole in memory, about 50 times its size; YAML parsed by
# the pure-Python loader, whose depth limit is an error and not a crash) of 16 MiB is some 80000
# poses; an .npz's arrays, unpacked, as large as a log.
MAX_POSE_FILE_BYTES = 128 << 20
MAX_DOCUMENT_BYTES = 16 << 20
_ANGLE_LIMIT = 1e4

_TIME_NAMES = ("timestamp", "t", "time", "stamp", "t_s", "time_s", "sec", "secs", "seconds")
_IMAGE_NAMES = ("image", "image_name", "img", "filename", "file", "frame", "name")
_POS_SETS = (("x", "y", "z"), ("tx", "ty", "tz"), ("px", "py", "pz"), ("pos_x", "pos_y", "pos_z"),
             ("x_m", "y_m", "z_m"), ("x_mm", "y_mm", "z_mm"),
             ("actual_tcp_pose_0", "actual_tcp_pose_1", "actual_tcp_pose_2"))
_ROTVEC_SETS = (("rx", "ry", "rz"), ("rvec_x", "rvec_y", "rvec_z"), ("rvec0", "rvec1", "rvec2"),
                ("actual_tcp_pose_3", "actual_tcp_pose_4", "actual_tcp_pose_5"))
_QUAT_SETS = (("qx", "qy", "qz", "qw"), ("quat_x", "quat_y", "quat_z", "quat_w"),
              ("ox", "oy", "oz", "ow"))
_RPY_SETS = (("roll", "pitch", "yaw"), ("roll_deg", "pitch_deg", "yaw_deg"),
             ("roll_rad", "pitch_rad", "yaw_rad"))
# Vendor angle triples, each with the form its controller documents (still only an assumption
# here, so the convention check tries the others): KUKA A,B,C = Rz(A) Ry(B) Rx(C), degrees;
# FANUC W,P,R = Rz(R) Ry(P) Rx(W), degrees.
_VENDOR_SETS = ((("a", "b", "c"), "euler-ZYX-deg"), (("w", "p", "r"), "euler-xyz-deg"))
# Numbered quaternions: ABB's q1..q4 put the scalar first; the order is an assumption.
_QNUM_SETS = ((("q1", "q2", "q3", "q4"), "quat-wxyz"), (("q0", "q1", "q2", "q3"), "quat-wxyz"))
_ROTATION_RE = re.compile(r"^(rotvec|matrix|quat-xyzw|quat-wxyz|euler-([xyzXYZ]{3})-(deg|rad))$")
_NUM_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf)", re.I)


@dataclass(frozen=True)
class PoseSeries:
    """Poses of one kind in their canonical direction (robot `T_base_tcp`, camera `T_cam_board`).

    `T` (n, 4, 4) metres; `t_s` (n,) seconds or None; `names` (image/file stems) or None; `source`
    the path read; `form` what was read and assumed (format, units and their source, rotation form,
    direction, time column, candidates the file leaves open, warnings).
    """

    T: np.ndarray
    t_s: np.ndarray | None
    names: list[str] | None
    source: str
    form: dict = field(default_factory=dict)
    kind: str = "robot"

    def __post_init__(self):
        T = np.asarray(self.T, dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
            raise InputError(f"expected (n, 4, 4) poses, got shape {T.shape}", path=self.source)
        if not np.all(np.isfinite(T)):
            raise InputError("expected finite poses", path=self.source)
        object.__setattr__(self, "T", T)
        if self.t_s is not None:
            t = np.asarray(self.t_s, dtype=float)
            if t.shape != (T.shape[0],):
                raise InputError(f"expected {T.shape[0]} times, got shape {t.shape}", path=self.source)
            object.__setattr__(self, "t_s", t)
        if self.names is not None:
            if len(self.names) != T.shape[0]:
                raise InputError(f"expected {T.shape[0]} names, got {len(self.names)}",
                                 path=self.source)
            object.__setattr__(self, "names", [str(n) for n in self.names])
        if self.kind not in KINDS:
            raise InputError(f"expected kind robot or camera, got '{self.kind}'", path=self.source)

    def __len__(self) -> int:
        return int(self.T.shape[0])

    @property
    def name(self) -> str:
        return CANONICAL[self.kind]

    def subset(self, index) -> "PoseSeries":
        idx = np.asarray(index)
        names = None if self.names is None else [self.names[i] for i in np.arange(len(self))[idx]]
        return PoseSeries(self.T[idx], None if self.t_s is None else self.t_s[idx], names,
                          self.source, dict(self.form), self.kind)


# ---------------------------------------------------------------------------------- raw samples

@dataclass
class _Raw:
    """What a format parser found, still in file units and file direction."""

    fmt: str
    pos: np.ndarray                       # (n, 3) file units
    rot: np.ndarray                       # (n, 3) angles, (n, 4) quaternion, or (n, 3, 3) matrix
    rot_kind: str                         # 'matrix' | 'angles' | 'quat'
    lines: list                           # each sample's file line, or "item k" (for messages)
    rot_fields: tuple = ()                # column names holding the rotation
    rot_default: str | None = None        # form taken when no option says otherwise
    rot_stated: bool | str = False        # True: the format fixes it; "columns": names suggest it
    t: np.ndarray | None = None
    t_field: str | None = None
    names: list[str] | None = None
    units: str | None = None              # set when the format fixes the units
    inverted: bool | None = None          # set when the format fixes the direction
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def _fail(msg, path, line=None, fld=None):
    """Raise InputError.  `line` is a file line (int) or, for forms without lines, a sample's
    place (str: "item 3", a folder's file name), which is then named as (part of) the field."""
    if isinstance(line, str):
        line, fld = None, line if fld is None else f"{line}.{fld}"
    raise InputError(msg, path=str(path), line=line, field=fld)


def _items(n: int) -> list[str]:
    """Where the samples of a form without lines are (JSON, YAML, npz): "item 0", "item 1", ..."""
    return [f"item {i}" for i in range(n)]


def _to_float(text, path, line, fld):
    try:
        v = float(str(text).strip())
    except (TypeError, ValueError, OverflowError):
        _fail(f"expected a number, got '{str(text)[:40]}'", path, line, fld)
    if not math.isfinite(v):
        _fail(f"expected a finite number, got '{str(text)[:40]}'", path, line, fld)
    return v


def _finite_array(values, path, lines, what):
    try:
        a = np.array(values, dtype=float)
    except (TypeError, ValueError, OverflowError):
        _fail(f"expected numbers for {what}", path)
    if a.size and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0][0] if a.ndim else 0
        _fail(f"expected finite numbers for {what}, got NaN or infinity", path,
              lines[int(bad)] if lines and bad < len(lines) else None)
    return a


# ------------------------------------------------------------------------------------ text forms

def _check_size(path: Path, size: int, limit: int, what: str = "a pose file") -> None:
    if size > limit:
        _fail(f"expected {what} of at most {limit >> 20} MiB, got {size / 2**20:.0f} MiB", path)


def _read_text(path: Path) -> str:
    try:
        _check_size(path, path.stat().st_size, MAX_POSE_FILE_BYTES)
        data = path.read_bytes()
    except OSError as exc:
        _fail(f"cannot read the file ({exc.strerror or exc})", path)
    if b"\x00" in data:
        _fail("expected a text file, found binary data (NUL bytes)", path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        _fail(f"expected UTF-8 text, got an undecodable byte at offset {exc.start}", path)


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _content_lines(text: str):
    """(line_no, stripped) of non-empty, non-comment lines."""
    out = []
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#") or s.startswith("%") or s.startswith("//"):
            continue
        out.append((i, s))
    return out


def _split_numbers(s: str):
    return [tok for tok in re.split(r"[,;\s]+", s.strip().strip("[]")) if tok]


def _parse_text(path: Path, text: str) -> _Raw:
    lines = _content_lines(text)
    if not lines:
        _fail("expected pose data, found an empty file", path)
    first_no, first = lines[0]
    toks = _split_numbers(first)
    if first.lower().lstrip().startswith("p["):
        return _parse_ur_literals(path, lines)
    if not all(_is_number(t) for t in toks):
        return _parse_csv(path, text)
    rows = []
    for no, s in lines:
        vals = _split_numbers(s)
        rows.append((no, [_to_float(v, path, no, f"column {k + 1}") for k, v in enumerate(vals)]))
    widths = {len(r) for _, r in rows}
    # Tabb: a count line, then that many 4x4 matrices.
    if len(rows[0][1]) == 1 and len(rows) > 1 and all(len(r) == 4 for _, r in rows[1:]):
        n = rows[0][1][0]
        if n != int(n) or n < 1:
            _fail(f"expected a positive pose count on the first line, got {n}", path, rows[0][0])
        n = int(n)
        if len(rows) - 1 != 4 * n:
            _fail(f"the first line announces {n} matrices (expected {4 * n} rows of 4 numbers), "
                  f"found {len(rows) - 1} rows", path, rows[-1][0])
        return _matrices_from_rows(path, rows[1:], "tabb-count-4x4")
    if widths == {4}:
        if len(rows) % 4:
            _fail(f"expected 4x4 matrices (a multiple of 4 rows of 4 numbers), found {len(rows)} rows",
                  path, rows[-1][0])
        return _matrices_from_rows(path, rows, "matrix-4x4-text")
    if len(widths) != 1:
        for no, r in rows:
            if len(r) != len(rows[0][1]):
                _fail(f"expected {len(rows[0][1])} numbers as on the first data line, got {len(r)}",
                      path, no)
    w = widths.pop()
    A = np.array([r for _, r in rows], dtype=float)
    nos = [no for no, _ in rows]
    if w == 8:      # TUM: t tx ty tz qx qy qz qw
        return _Raw("tum", A[:, 1:4], A[:, 4:8], "quat", nos, ("qx", "qy", "qz", "qw"),
                    "quat-xyzw", True, t=A[:, 0], t_field="column 1 (TUM time)")
    if w == 7:      # x y z + quaternion of unstated order
        return _Raw("rows-7", A[:, :3], A[:, 3:7], "quat", nos, ("q0", "q1", "q2", "q3"),
                    "quat-xyzw", False)
    if w == 6:      # x y z + three angles (UR style by default)
        return _Raw("rows-6", A[:, :3], A[:, 3:6], "angles", nos, ("a0", "a1", "a2"), "rotvec", False)
    if w in (12, 16):
        M = np.zeros((len(A), 4, 4))
        M[:, :3, :] = A[:, :12].reshape(-1, 3, 4)
        M[:, 3, :] = A[:, 12:16] if w == 16 else [0, 0, 0, 1]
        _check_last_row(path, M, nos)
        return _Raw(f"rows-{w}", M[:, :3, 3], M[:, :3, :3], "matrix", nos, ("matrix",), "matrix",
                    True)
    _fail(f"expected rows of 4 (matrix), 6 (x y z rx ry rz), 7 (x y z + quaternion), 8 (TUM), 12 "
          f"or 16 numbers, or a header line, got {w} numbers", path, first_no)


def _check_last_row(path, M, nos):
    dev = np.abs(M[:, 3, :] - [0, 0, 0, 1]).max(axis=1)
    if np.any(dev > 1e-6):
        i = int(np.argmax(dev > 1e-6))
        _fail(f"expected the last matrix row 0 0 0 1, got {M[i, 3].tolist()}", path, nos[i])


def _matrices_from_rows(path, rows, fmt) -> _Raw:
    M = np.array([r for _, r in rows], dtype=float).reshape(-1, 4, 4)
    nos = [rows[4 * k][0] for k in range(len(M))]
    bottom_nos = [rows[4 * k + 3][0] for k in range(len(M))]
    _check_last_row(path, M, bottom_nos)
    return _Raw(fmt, M[:, :3, 3], M[:, :3, :3], "matrix", nos, ("matrix",), "matrix", True)


def _parse_ur_literals(path, lines) -> _Raw:
    vals, nos = [], []
    for no, s in lines:
        m = re.match(r"^\s*p?\s*\[(.*)\]\s*$", s)
        parts = m.group(1).split(",") if m else []
        if len(parts) != 6:
            _fail(f"expected a UR pose 'p[x, y, z, rx, ry, rz]', got '{s[:60]}'", path, no)
        vals.append([_to_float(p.strip(), path, no, f"element {k + 1}")
                     for k, p in enumerate(parts)])
        nos.append(no)
    A = np.array(vals)
    return _Raw("ur-literal", A[:, :3], A[:, 3:], "angles", nos, ("rx", "ry", "rz"), "rotvec", True,
                units="m")


def _norm_header(h: str) -> str:
    return re.sub(r"[\s\-]+", "_", str(h).strip().strip('"').strip("'").lower())


def _sniff_delimiter(header_line: str) -> str:
    for d in (",", ";", "\t"):
        if d in header_line:
            return d
    return " "


def _parse_csv(path: Path, text: str) -> _Raw:
    # Comment lines before the header (TUM-style '# timestamp tx ...') are skipped.
    body_lines = text.splitlines()
    start = 0
    while start < len(body_lines) and (not body_lines[start].strip()
                                       or body_lines[start].lstrip().startswith(("#", "%", "//"))):
        start += 1
    delim = _sniff_delimiter(body_lines[start])
    sub = "\n".join(body_lines[start:])
    try:
        if delim == " ":
            rows = [(start + i + 1, [c for c in re.split(r"\s+", ln.strip()) if c])
                    for i, ln in enumerate(body_lines[start:])]
        else:
            reader = csv.reader(io.StringIO(sub), delimiter=delim)
            rows = []
            for rec in reader:
                rows.append((start + reader.line_num, rec))
    except csv.Error as exc:
        _fail(f"expected CSV, got a malformed line ({exc})", path)
    rows = [(no, [c.strip() for c in r]) for no, r in rows
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    header_no, header = rows[0]
    cols = [_norm_header(h) for h in header]
    if len(set(cols)) != len(cols):
        dup = next(c for c in cols if cols.count(c) > 1)
        _fail(f"expected unique column names, '{dup}' appears twice", path, header_no, dup)
    data = rows[1:]
    if not data:
        _fail("expected data lines after the header, found none", path, header_no)
    return _records_to_raw(path, cols, data, "csv", header_no)


def _find_set(cols, sets):
    for s in sets:
        if all(c in cols for c in s):
            return s
    return None


class _Columns:
    """Named columns over data rows (strings or numbers), read with the row's line in messages."""

    def __init__(self, path, cols, data):
        self.path, self.cols, self.data = path, cols, data
        self.idx = {c: k for k, c in enumerate(cols)}
        self.nos = [no for no, _ in data]

    def has(self, names) -> bool:
        return all(c in self.idx for c in names)

    def values(self, name, conv_float=True) -> list:
        k = self.idx[name]
        if conv_float:
            # Every field a plain finite number (the usual file): one pass; anything else takes
            # the checked pass below, which names the first bad row.
            try:
                col = [r[k] for _, r in self.data]
                if all(type(v) is str for v in col):
                    out = [float(v) for v in col]
                    if all(map(math.isfinite, out)):
                        return out
            except (IndexError, ValueError, OverflowError):
                pass
        out = []
        for no, r in self.data:
            if k >= len(r):
                _fail(f"expected a value (the row has {len(r)} of {len(self.cols)} columns)",
                      self.path, no, name)
            if isinstance(r[k], str) and r[k] == "":
                _fail("expected a value, found an empty field", self.path, no, name)
            out.append(_to_float(r[k], self.path, no, name) if conv_float else str(r[k]))
        return out

    def floats(self, names) -> np.ndarray:
        """(n, len(names)) float array of the named columns."""
        return np.array([self.values(c) for c in names], dtype=float).T


@dataclass(frozen=True)
class _RotField:
    """The rotation a parser found: values, their kind, the form taken by default, and whether the
    format fixes it (True), the column names suggest it ("columns") or it is assumed (False)."""

    rot: np.ndarray
    kind: str
    default: str
    stated: bool | str
    fields: tuple


def _units_from_columns(pos_set, is_rtde: bool) -> str | None:
    """Units the column names fix (`x_mm`, `x_m`, the ur_rtde recording), else None."""
    if pos_set and pos_set[0].endswith("_mm"):
        return "mm"
    if pos_set and pos_set[0].endswith("_m"):
        return "m"
    return "m" if is_rtde else None


def _matrix_from_columns(c: _Columns):
    """(positions, _RotField) from 16 matrix entries `m00..m33` / `r11..r44`, or None."""
    mat16 = [f"m{i}{j}" for i in range(4) for j in range(4)]
    r16 = [f"r{i}{j}" for i in range(1, 5) for j in range(1, 5)]
    if not (c.has(mat16) or c.has(r16)):
        return None
    M = c.floats(mat16 if c.has(mat16) else r16).reshape(-1, 4, 4)
    _check_last_row(c.path, M, c.nos)
    return M[:, :3, 3], _RotField(M[:, :3, :3], "matrix", "matrix", True, ("matrix",))


def _rotation_from_columns(c: _Columns, is_rtde: bool, header_no, notes: list) -> _RotField:
    """The rotation columns, tried in order: 3x3 entries, quaternion, rotation vector, numbered
    quaternion (ABB), vendor angles (KUKA, FANUC), roll/pitch/yaw.  Assumptions go to `notes`."""
    cols = c.cols
    q = _find_set(cols, _QUAT_SETS)
    qw_first = _find_set(cols, (("qw", "qx", "qy", "qz"),))
    rv = _find_set(cols, _ROTVEC_SETS)
    rpy = _find_set(cols, _RPY_SETS)
    r9 = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]
    if c.has(r9):
        return _RotField(c.floats(r9).reshape(-1, 3, 3), "matrix", "matrix", True, ("r11..r33",))
    if q or qw_first:
        s = q or ("qx", "qy", "qz", "qw")
        return _RotField(c.floats(s), "quat", "quat-xyzw", True, s)
    if rv:
        # UR's recording is a rotation vector by definition; docs/pose-formats.md names rx,ry,rz
        # a rotation vector too, but pendants label RPY the same way: the check tries the others.
        return _RotField(c.floats(rv), "angles", "rotvec", True if is_rtde else "columns", rv)
    qnum = next(((st, d) for st, d in _QNUM_SETS if c.has(st)), None)
    if qnum:
        st, dflt = qnum
        notes.append(f"quaternion columns {','.join(st)}: scalar first assumed")
        return _RotField(c.floats(st), "quat", dflt, False, st)
    vendor = next(((st, d) for st, d in _VENDOR_SETS if c.has(st)), None)
    if not rpy and vendor:
        st, dflt = vendor
        notes.append(f"angle columns {','.join(st)}: {dflt} assumed (vendor convention)")
        return _RotField(c.floats(st), "angles", dflt, False, st)
    if rpy:
        rot = c.floats(rpy)
        unit = "deg" if rpy[0].endswith("_deg") else "rad" if rpy[0].endswith("_rad") else None
        if unit is None:
            unit = "rad" if np.abs(rot).max(initial=0) <= 2 * math.pi + 1e-9 else "deg"
        notes.append("roll,pitch,yaw without a stated order: extrinsic xyz (ROS/UR RPY) assumed")
        return _RotField(rot, "angles", f"euler-xyz-{unit}", False, rpy)
    _fail("expected rotation columns rx,ry,rz (rotation vector), qx,qy,qz,qw, roll,pitch,yaw "
          f"or matrix entries, found columns {cols}", c.path, header_no)


def _time_from_columns(c: _Columns, time_column, header_no):
    """(times or None, the column they came from): the option's column, else the first of
    `_TIME_NAMES` present."""
    tcol = _norm_header(time_column) if time_column else None
    if tcol:
        if tcol not in c.idx:
            _fail(f"expected the time column '{time_column}' named by the option, found columns "
                  f"{c.cols}", c.path, header_no, time_column)
        t_field = tcol
    else:
        t_field = next((n for n in _TIME_NAMES if n in c.idx), None)
    if not t_field:
        return None, None
    return np.array(c.values(t_field), dtype=float), t_field


def _names_from_columns(c: _Columns):
    """Image stems from the first of `_IMAGE_NAMES` present, or None."""
    img = next((n for n in _IMAGE_NAMES if n in c.idx), None)
    if not img:
        return None
    names = [Path(v.replace("\\", "/")).stem if v else v for v in c.values(img, conv_float=False)]
    for no, nm in zip(c.nos, names):
        if not nm:
            _fail("expected an image name", c.path, no, img)
    return names


def _records_to_raw(path, cols, data, fmt, header_no=None, time_column=None) -> _Raw:
    """Column names + rows of strings/numbers -> _Raw (CSV, and JSON/YAML flat records)."""
    c = _Columns(path, cols, data)
    for no, r in data:
        if len(r) > len(cols):
            _fail(f"expected {len(cols)} values as in the header, got {len(r)}", path, no)
    is_rtde = "actual_tcp_pose_0" in cols
    if is_rtde:
        fmt = "ur_rtde-csv"
    pos_set = _find_set(cols, _POS_SETS)
    notes = []
    found = _matrix_from_columns(c)
    if found is None:
        if pos_set is None:
            _fail("expected position columns x,y,z (or tx,ty,tz, actual_TCP_pose_0..2, or 16 matrix "
                  f"entries m00..m33), found columns {cols}", path, header_no)
        found = c.floats(pos_set), _rotation_from_columns(c, is_rtde, header_no, notes)
    pos, rf = found
    t, t_field = _time_from_columns(c, time_column, header_no)
    raw = _Raw(fmt, pos, rf.rot, rf.kind, c.nos, rf.fields, rf.default, rf.stated, t=t,
               t_field=t_field, names=_names_from_columns(c),
               units=_units_from_columns(pos_set, is_rtde), notes=notes)
    raw.extra["columns"] = cols
    if "host_time" in c.idx:
        raw.extra["time_columns_available"] = [n for n in ("timestamp", "host_time") if n in c.idx]
    return raw


# ------------------------------------------------------------------------------ JSON / YAML forms

_ROBOT_KEYS = ("t_base_tcp", "robot", "robot_pose", "base_tcp", "gripper2base", "t_base_eef",
               "eef", "tcp", "hand")
_CAMERA_KEYS = ("t_cam_board", "camera", "camera_pose", "target2cam", "board", "t_cam_target",
                "cam", "eye", "object", "obj")
_GENERIC_KEYS = ("t", "matrix", "pose", "transform", "m")
_LIST_KEYS = ("poses", "samples", "data", "transforms", "matrices", "items", "records")


def _is_matrix(v) -> bool:
    return (isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) and len(r) == 4
                                                        for r in v)) or \
           (isinstance(v, list) and len(v) == 16 and all(_scalar(x) for x in v))


def _scalar(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _load_document(path: Path, text: str, loader: str):
    """The parsed JSON or YAML document; a parser error becomes InputError with its line."""
    _check_size(path, len(text.encode("utf-8")), MAX_DOCUMENT_BYTES, f"a {loader.upper()} pose file")
    try:
        if loader == "json":
            return json.loads(text)
        from pipeline.core.fileio import load_yaml_bounded
        return load_yaml_bounded(text, path)
    except InputError:
        raise
    except RecursionError:
        _fail(f"expected {loader.upper()}, the document nests too deeply", path)
    except Exception as exc:  # the parsers raise their own error families
        mark = getattr(exc, "problem_mark", None)
        line = getattr(exc, "lineno", None) or (mark.line + 1 if mark is not None else None)
        _fail(f"expected valid {loader.upper()} ({str(exc).splitlines()[0][:80]})", path, line)


def _pose_list(path: Path, doc, kind: str, loader: str):
    """(the list of pose items, format name): the document itself, or the list under a key naming
    the kind's poses (`T_base_tcp`, `camera_poses`, ...) or a generic one (`poses`, `samples`)."""
    fmt = loader
    if isinstance(doc, dict):
        sided = _CAMERA_KEYS if kind == "camera" else _ROBOT_KEYS
        key = next((k for k in doc if str(k).lower() in sided + tuple(
            s + "_poses" for s in sided) and isinstance(doc[k], list)), None)
        key = key or next((k for k in doc if str(k).lower() in _LIST_KEYS
                           and isinstance(doc[k], list)), None)
        if key is None:
            _fail(f"expected a list of poses, or a mapping with one of the keys {list(_LIST_KEYS)}, "
                  f"got keys {[str(k) for k in list(doc)[:8]]}", path)
        doc = doc[key]
        fmt = f"{loader}:{key}"
    if not isinstance(doc, list) or not doc:
        _fail(f"expected a non-empty list of poses, got {type(doc).__name__}", path)
    return doc, fmt


def _structured_pairs(path: Path, doc: list, kind: str, fmt: str) -> _Raw:
    """moveit_calibration's pose_samples.json: [[T_eef_wrt_world, T_obj_wrt_sensor], ...]; robot
    poses are element 0 of each item, camera poses element 1."""
    pair_index = 0 if kind == "robot" else 1
    mats = []
    for i, item in enumerate(doc):
        if not (isinstance(item, list) and len(item) == 2 and _is_matrix(item[pair_index])):
            _fail("expected a [robot 4x4, camera 4x4] pair like item 0", path, None, f"item {i}")
        mats.append(item[pair_index])
    M = _matrix_stack(path, mats)
    raw = _Raw(f"{fmt}-pairs", M[:, :3, 3], M[:, :3, :3], "matrix", _items(len(M)),
               ("matrix",), "matrix", True)
    raw.notes.append(f"pair file: {kind} poses are element {pair_index} of each item")
    return raw


def _structured_matrices(path: Path, doc: list, fmt: str) -> _Raw:
    for i, item in enumerate(doc):
        if not _is_matrix(item):
            _fail("expected a 4x4 matrix like item 0", path, None, f"item {i}")
    M = _matrix_stack(path, doc)
    return _Raw(f"{fmt}-matrices", M[:, :3, 3], M[:, :3, :3], "matrix", _items(len(M)),
                ("matrix",), "matrix", True)


def _structured_numbers(path: Path, doc: list, fmt: str) -> _Raw:
    """Items of 6 (x y z + three angles, rotation vector assumed) or 7 numbers (x y z + a
    quaternion, xyzw assumed)."""
    width = len(doc[0])
    for i, item in enumerate(doc):
        if not (isinstance(item, list) and len(item) == width and all(_scalar(x) for x in item)):
            _fail(f"expected {width} numbers like item 0", path, None, f"item {i}")
    A = _finite_array(doc, path, None, "poses")
    if width == 6:
        return _Raw(f"{fmt}-6", A[:, :3], A[:, 3:], "angles", _items(len(A)),
                    ("a0", "a1", "a2"), "rotvec", False)
    return _Raw(f"{fmt}-7", A[:, :3], A[:, 3:], "quat", _items(len(A)),
                ("q0", "q1", "q2", "q3"), "quat-xyzw", False)


def _parse_structured(path: Path, text: str, kind: str, loader: str, time_column) -> _Raw:
    doc, fmt = _pose_list(path, _load_document(path, text, loader), kind, loader)
    first = doc[0]
    if isinstance(first, list) and len(first) == 2 and all(_is_matrix(m) for m in first):
        return _structured_pairs(path, doc, kind, fmt)
    if _is_matrix(first):
        return _structured_matrices(path, doc, fmt)
    if isinstance(first, dict):
        return _records(path, doc, kind, fmt, time_column)
    if isinstance(first, list) and all(_scalar(x) for x in first) and len(first) in (6, 7):
        return _structured_numbers(path, doc, fmt)
    _fail("expected items that are 4x4 matrices, [robot, camera] pairs, records, or 6/7-number "
          "poses", path, None, "item 0")


def _matrix_stack(path, mats):
    out = []
    for i, m in enumerate(mats):
        if len(m) == 16:
            m = [m[0:4], m[4:8], m[8:12], m[12:16]]
        for r in m:
            for x in r:
                if not _scalar(x):
                    _fail(f"expected a number, got {type(x).__name__} {str(x)[:30]!r}", path, None,
                          f"item {i}")
        out.append(m)
    M = _finite_array(out, path, None, "matrices")
    _check_last_row(path, M, _items(len(M)))
    return M


def _is_pose_value(v) -> bool:
    return _is_matrix(v) or (isinstance(v, list) and len(v) == 6)


def _records(path, doc, kind, fmt, time_column) -> _Raw:
    keys0 = {str(k).lower(): k for k in doc[0]}
    sided = (_CAMERA_KEYS if kind == "camera" else _ROBOT_KEYS) + _GENERIC_KEYS
    # The first pose-like key holding a pose: `t` is a generic pose key, but also a time.
    mkey = next((keys0[k] for k in sided if k in keys0 and _is_pose_value(doc[0][keys0[k]])), None)
    if mkey is not None:
        items, times, names = [], [], []
        tkey = next((keys0[k] for k in ((str(time_column).lower(),) if time_column else _TIME_NAMES)
                     if k in keys0), None)
        if time_column and tkey is None:
            _fail(f"expected the time key '{time_column}' named by the option", path, None,
                  time_column)
        ikey = next((keys0[k] for k in _IMAGE_NAMES if k in keys0), None)
        for i, rec in enumerate(doc):
            if not isinstance(rec, dict) or mkey not in rec:
                _fail(f"expected a record with key '{mkey}' like item 0", path, None, f"item {i}")
            items.append(rec[mkey])
            if tkey is not None:
                times.append(_to_float(rec.get(tkey), path, None, f"item {i}.{tkey}"))
            if ikey is not None:
                names.append(Path(str(rec.get(ikey, "")).replace("\\", "/")).stem)
        if all(_is_matrix(m) for m in items):
            M = _matrix_stack(path, items)
            raw = _Raw(f"{fmt}-records", M[:, :3, 3], M[:, :3, :3], "matrix", _items(len(M)),
                       ("matrix",), "matrix", True)
        elif all(isinstance(m, list) and len(m) == 6 and all(_scalar(x) for x in m) for m in items):
            A = _finite_array(items, path, None, str(mkey))
            raw = _Raw(f"{fmt}-records", A[:, :3], A[:, 3:], "angles", _items(len(A)),
                       (str(mkey),), "rotvec", False)
        else:
            _fail(f"expected every '{mkey}' to be a 4x4 matrix or 6 numbers", path, None, str(mkey))
        raw.t = np.array(times) if tkey is not None else None
        raw.t_field = str(tkey) if tkey is not None else None
        raw.names = names if ikey is not None else None
        return raw
    # flat records: the CSV column logic on the keys
    cols = [_norm_header(k) for k in doc[0]]
    orig = list(doc[0])
    data = []
    for i, rec in enumerate(doc):
        if not isinstance(rec, dict):
            _fail("expected a record (mapping) like item 0", path, None, f"item {i}")
        row = []
        for k in orig:
            v = rec.get(k, "")
            if isinstance(v, (list, dict)):
                _fail(f"expected a scalar, got a {type(v).__name__}", path, None, f"item {i}.{k}")
            row.append("" if v is None else str(v))
        data.append((f"item {i}", row))
    return _records_to_raw(path, cols, data, f"{fmt}-records", None, time_column)


# ------------------------------------------------------------------------------------- npz form

def _npz_unpacked_bytes(path: Path) -> int:
    """The archive's members' sizes unpacked, from its directory (0 if it is no zip: np.load says)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return sum(i.file_size for i in z.infolist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return 0


def _parse_npz(path: Path) -> _Raw:
    try:
        _check_size(path, path.stat().st_size, MAX_POSE_FILE_BYTES, "an .npz archive")
    except OSError as exc:
        _fail(f"cannot read the file ({exc.strerror or exc})", path)
    _check_size(path, _npz_unpacked_bytes(path), MAX_POSE_FILE_BYTES, "an .npz archive (unpacked)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k.lower(): np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # numpy/zipfile raise many types on corrupt archives
        _fail(f"expected a NumPy .npz archive ({type(exc).__name__}: {str(exc)[:60]})", path)
    for k in ("t", "t_cam_board", "t_base_tcp", "poses", "matrix", "matrices", "transform", "pose"):
        if k in arrays and arrays[k].shape[-2:] == (4, 4) and arrays[k].dtype.kind in "fiu":
            M = _finite_array(arrays[k].reshape(-1, 4, 4), path, None, k)
            _check_last_row(path, M, _items(len(M)))
            return _Raw("npz-matrix", M[:, :3, 3], M[:, :3, :3], "matrix", _items(len(M)),
                        (k,), "matrix", True)
    rk = next((k for k in ("rvec", "rvecs", "rotvec", "r") if k in arrays), None)
    tk = next((k for k in ("tvec", "tvecs", "t_m", "tvec_m", "t") if k in arrays), None)
    if rk is None or tk is None:
        _fail(f"expected arrays rvec and tvec (or a 4x4 array 'T'), found {sorted(arrays)}", path)
    for k in (rk, tk):
        if arrays[k].dtype.kind not in "fiu" or arrays[k].size % 3 or arrays[k].size == 0:
            _fail(f"expected a multiple of 3 numbers, got shape {arrays[k].shape}", path, None, k)
    r = _finite_array(arrays[rk].reshape(-1, 3), path, None, rk)
    t = _finite_array(arrays[tk].reshape(-1, 3), path, None, tk)
    if len(r) != len(t):
        _fail(f"expected as many rvecs as tvecs, got {len(r)} and {len(t)}", path)
    # OpenCV's rvec is a rotation vector by definition.
    return _Raw("npz-rvec-tvec", t, r, "angles", _items(len(r)), (rk,), "rotvec", True)


# ---------------------------------------------------------------------------------- folder form

def _natural_key(s: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)]


_BOARD_PREFIX = ("board", "target", "camera", "cam", "marker", "object")


def _folder_files(path: Path, kind: str) -> list[Path]:
    files = [p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")]
    npz = [p for p in files if p.suffix.lower() == ".npz"]
    txt = [p for p in files if p.suffix.lower() in (".txt", ".csv", ".json", ".yaml", ".yml")
           and p.name.lower() not in ("readme.txt", "notes.txt")]
    board_txt = [p for p in txt if p.stem.lower().startswith(_BOARD_PREFIX)]
    robot_txt = [p for p in txt if p not in board_txt]
    if kind == "camera":
        chosen = npz or board_txt
    else:
        chosen = robot_txt or ([] if npz else txt)
    return sorted(chosen, key=lambda p: _natural_key(p.name))


def _parse_folder(path: Path, kind: str, time_column) -> _Raw:
    files = _folder_files(path, kind)
    if not files:
        _fail(f"expected {kind} pose files in the folder (pose_*.txt for robot poses, *.npz or "
              f"board*.txt for camera poses), found none", path)
    parts = []
    for f in files:
        raw = _parse_file(f, kind, time_column)
        if len(raw.pos) != 1:
            _fail(f"expected one pose per file in a pose folder, got {len(raw.pos)}", f)
        parts.append(raw)
    kinds = {p.rot_kind for p in parts}
    if len(kinds) != 1:
        _fail(f"expected every file in the folder in one form, found {sorted(kinds)}", path)
    p0 = parts[0]
    raw = _Raw(f"folder[{p0.fmt}]", np.concatenate([p.pos for p in parts]),
               np.concatenate([p.rot for p in parts]), p0.rot_kind, [f.name for f in files],
               p0.rot_fields, p0.rot_default, p0.rot_stated, units=p0.units,
               names=[f.stem for f in files])
    raw.extra["files"] = [f.name for f in files]
    return raw


# -------------------------------------------------------------------------------- dispatch, build

def _parse_file(path: Path, kind: str, time_column) -> _Raw:
    suf = path.suffix.lower()
    if suf == ".npz":
        return _parse_npz(path)
    text = _read_text(path)
    head = re.sub(r"\s+", "", text[:64])
    if suf == ".json" or (suf not in (".yaml", ".yml") and head.startswith(("{", "[[", "[{"))):
        return _parse_structured(path, text, kind, "json", time_column)
    if suf in (".yaml", ".yml"):
        return _parse_structured(path, text, kind, "yaml", time_column)
    raw = _parse_text(path, text)
    if time_column and raw.t_field != _norm_header(time_column):
        if raw.fmt in ("csv", "ur_rtde-csv"):
            raw = _reparse_csv_time(path, text, time_column)
        else:
            _fail(f"the option names the time column '{time_column}' but this {raw.fmt} file has "
                  "no named columns", path, None, time_column)
    return raw


def _reparse_csv_time(path, text, time_column) -> _Raw:
    lines = text.splitlines()
    start = 0
    while start < len(lines) and (not lines[start].strip()
                                  or lines[start].lstrip().startswith(("#", "%", "//"))):
        start += 1
    delim = _sniff_delimiter(lines[start])
    if delim == " ":
        rows = [(start + i + 1, [c for c in re.split(r"\s+", ln.strip()) if c])
                for i, ln in enumerate(lines[start:])]
    else:
        reader = csv.reader(io.StringIO("\n".join(lines[start:])), delimiter=delim)
        rows = [(start + reader.line_num, rec) for rec in reader]
    rows = [(no, [c.strip() for c in r]) for no, r in rows if r and any(c.strip() for c in r)]
    cols = [_norm_header(h) for h in rows[0][1]]
    return _records_to_raw(path, cols, rows[1:], "csv", rows[0][0], time_column)


def _parse_rotation_option(rotation: str | None, path) -> tuple[str, str | None, str | None]:
    if rotation is None:
        return None, None, None
    m = _ROTATION_RE.match(str(rotation).strip())
    if not m:
        _fail(f"expected --rotation rotvec, quat-xyzw, quat-wxyz, euler-<order>-deg|rad (e.g. "
              f"euler-xyz-deg, euler-ZYX-rad) or matrix, got '{rotation}'", path, None, "rotation")
    order = m.group(2)
    if order and order.islower() == order.isupper():
        _fail(f"expected an Euler order all lower (extrinsic) or all upper (intrinsic) case, got "
              f"'{order}'", path, None, "rotation")
    return m.group(1), order, m.group(3)


def rotation_candidates(raw_kind: str, values: np.ndarray) -> list[str]:
    """Rotation forms a file with this rotation field could plausibly hold, most likely first."""
    if raw_kind == "matrix":
        return ["matrix"]
    if raw_kind == "quat":
        return ["quat-xyzw", "quat-wxyz"]
    mx = float(np.abs(values).max(initial=0.0))
    norm = float(np.linalg.norm(values, axis=-1).max(initial=0.0))
    out = []
    if norm <= 2 * math.pi + 1e-6:
        out.append("rotvec")
    if mx <= 2 * math.pi + 1e-6:
        out += ["euler-xyz-rad", "euler-XYZ-rad"]
    # Degrees stay candidates even when radians fit: the convention check decides from the data.
    out += ["euler-xyz-deg", "euler-XYZ-deg"]
    return out


def _rotations(raw: _Raw, form: str, order, unit, path) -> np.ndarray:
    """(n, 3, 3) rotation matrices from the raw field under `form`, validated."""
    n = len(raw.pos)
    if raw.rot_kind == "matrix":
        if form not in ("matrix", None):
            _fail(f"the file holds rotation matrices, the option says '{form}'", path, None,
                  "rotation")
        return np.asarray(raw.rot, dtype=float).reshape(n, 3, 3)
    if raw.rot_kind == "quat":
        if form not in ("quat-xyzw", "quat-wxyz"):
            _fail(f"the file holds quaternions, expected --rotation quat-xyzw or quat-wxyz, got "
                  f"'{form}'", path, None, "rotation")
        q = np.asarray(raw.rot, dtype=float)
        if form == "quat-wxyz":
            q = np.concatenate([q[:, 1:], q[:, :1]], axis=1)
        nrm = np.linalg.norm(q, axis=1)
        dev = np.abs(nrm - 1.0)
        if np.any(dev > _QUAT_REPAIR):
            i = int(np.argmax(dev > _QUAT_REPAIR))
            _fail(f"expected a unit quaternion, got norm {nrm[i]:.6g}", path, raw.lines[i],
                  ",".join(raw.rot_fields))
        if np.any(dev > _QUAT_SILENT):
            raw.notes.append(f"{int(np.sum(dev > _QUAT_SILENT))} quaternions renormalised (largest "
                             f"norm error {dev.max():.2g})")
        return se3.so3_from_quat_xyzw(q / nrm[:, None])
    # three angles
    if form == "rotvec":
        return se3.so3_exp(np.asarray(raw.rot, dtype=float))
    if form == "euler":
        a = np.asarray(raw.rot, dtype=float)
        return se3.so3_from_euler(order, np.radians(a) if unit == "deg" else a)
    _fail(f"the file holds three rotation angles, expected --rotation rotvec or "
          f"euler-<order>-deg|rad, got '{form}'", path, None, "rotation")


def _validate_rotations(R, raw: _Raw, path):
    ortho = np.linalg.norm(np.swapaxes(R, -1, -2) @ R - np.eye(3), axis=(-2, -1))
    det = np.linalg.det(R)
    bad = (ortho > _DRIFT_REPAIR) | (det <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        _fail(f"expected a rotation matrix (orthonormal, det +1), got |R^T R - I| = {ortho[i]:.3g}, "
              f"det = {det[i]:.4g}", path, raw.lines[i] if raw.lines else None,
              ",".join(raw.rot_fields) or None)
    if np.any(ortho > _DRIFT_SILENT):
        raw.notes.append(f"{int(np.sum(ortho > _DRIFT_SILENT))} rotation matrices re-orthonormalised "
                         f"(largest |R^T R - I| = {ortho.max():.2g})")
    return se3.project_to_so3(R), float(ortho.max(initial=0.0))


def guess_units(pos: np.ndarray) -> tuple[str, float, str]:
    """(units, median translation norm, strength 'clear'|'weak') from translation magnitudes."""
    from pipeline.core.stats import median

    d = np.linalg.norm(pos, axis=1)
    med = median(d) if len(d) else 0.0
    if med > _MM_ABOVE:
        return "mm", med, "clear"
    if med < _M_BELOW:
        return "m", med, "clear"
    return ("mm" if med > math.sqrt(_MM_ABOVE * _M_BELOW) else "m"), med, "weak"


# What a parser may raise beyond InputError on malformed input (read_poses turns it into one line).
_PARSE_ERRORS = (ValueError, TypeError, KeyError, IndexError, OverflowError, UnicodeError,
                 AttributeError, RecursionError, MemoryError, csv.Error)


def read_poses(path, kind: str = "robot", units: str | None = None, rotation: str | None = None,
               inverted: bool | None = None, time_column: str | None = None) -> PoseSeries:
    """Read a pose file (or folder of one-pose files) into a `PoseSeries` of the kind's canonical
    poses (robot `T_base_tcp`, camera `T_cam_board`), metres.

    Options state what the file does not: `units` ('m'|'mm'), `rotation` ('rotvec', 'quat-xyzw',
    'quat-wxyz', 'euler-<order>-deg|rad', 'matrix'), `inverted` (the file holds `T_tcp_base` /
    `T_board_cam`), `time_column` (e.g. 'host_time').  What was read and what was assumed is in
    `form`.  Raises InputError (file, line, field, expectation) on anything malformed.
    """
    if kind not in KINDS:
        raise InputError(f"expected kind 'robot' or 'camera', got '{kind}'")
    if units is not None and units not in UNITS:
        raise InputError(f"expected units 'm' or 'mm', got '{units}'", path=str(path), field="units")
    p = Path(path)
    rot_form, order, unit = _parse_rotation_option(rotation, p)
    try:
        if p.is_dir():
            raw = _parse_folder(p, kind, time_column)
        elif p.is_file():
            raw = _parse_file(p, kind, time_column)
        elif p.exists():        # never opened: a FIFO would block the read
            raise InputError("expected a regular pose file or folder, found a FIFO, socket or "
                             "device", path=str(p))
        else:
            raise InputError("expected an existing pose file or folder, found nothing", path=str(p))
        return _build(raw, p, kind, units, rot_form, order, unit, rotation, inverted)
    except InputError:
        raise
    except _PARSE_ERRORS as exc:
        # A safety net: every path above validates, but the CLI promises one line for bad input.
        raise InputError(f"expected a pose file, could not parse it ({type(exc).__name__}: "
                         f"{str(exc)[:80]})", path=str(p)) from None


def read_rotation_forms(path, kind: str, forms, units: str | None = None,
                        time_column: str | None = None) -> dict:
    """{rotation form: T (n, 4, 4) as the file holds them (not inverted)} for each of `forms`
    that reads, the file parsed once: for each form what `read_poses(path, kind, units=units,
    rotation=form, inverted=False, time_column=time_column).T` gives; a form it would refuse
    (InputError) is left out, and so is every form when the file does not parse."""
    p = Path(path)
    if not (p.is_dir() or p.is_file()):
        return {}
    try:
        raw = _parse_folder(p, kind, time_column) if p.is_dir() else \
            _parse_file(p, kind, time_column)
        # what _build refuses whatever the rotation form, checked once
        pos = _checked_positions(raw, p)
        _checked_times(raw, p)
        scale = UNITS[units if units is not None else _units_choice(pos, None, raw)[0]]
    except (InputError, *_PARSE_ERRORS):
        return {}
    out = {}
    for form in forms:
        try:
            _parse_rotation_option(form, p)
            T = _poses(_rotation_matrices(raw, form, p)[0], pos * scale)
        except (InputError, *_PARSE_ERRORS):
            continue
        if np.all(np.isfinite(T)):
            out[form] = T
    return out


def _rotation_choice(raw: _Raw, n: int, rot_form, rotation):
    """(form name, its source, candidates): the option's form, else the format's, the columns' or
    the assumed default (replaced by the first candidate where the values rule it out)."""
    cands = rotation_candidates(raw.rot_kind, np.asarray(raw.rot).reshape(n, -1))
    if rot_form is not None:
        return rotation, "option", cands
    if raw.rot_stated == "columns":
        return raw.rot_default, "columns", cands
    if raw.rot_stated:
        return raw.rot_default, "format", cands
    form_name = raw.rot_default
    if form_name not in cands:
        plausible = not form_name.endswith("-rad") or \
            np.abs(np.asarray(raw.rot)).max(initial=0.0) <= 2 * math.pi + 1e-6
        if plausible:
            cands = [form_name] + cands
        else:
            form_name = cands[0]
    return form_name, "assumed", cands


def _units_choice(pos: np.ndarray, units, raw: _Raw):
    """(units, source, (guessed units, median |t| in file units, guess strength))."""
    guess = guess_units(pos)
    g_units, med, strength = guess
    if units is not None:
        return units, "option", guess
    if raw.units is not None:
        return raw.units, "format", guess
    return g_units, f"guess ({strength}: median |t| = {med:.4g} in file units)", guess


def _direction_choice(inverted, raw: _Raw):
    """(the file holds the inverse, source): the option, else the format, else not inverted."""
    if inverted is not None:
        return bool(inverted), "option"
    if raw.inverted is not None:
        return raw.inverted, "format"
    return False, "default"


def _checked_times(raw: _Raw, p: Path):
    """(times or None, count of repeated times); decreasing times are an InputError."""
    if raw.t is None:
        return None, 0
    t = _finite_array(raw.t, p, raw.lines, "time")
    d = np.diff(t)
    if np.any(d < 0):
        i = int(np.argmax(d < 0)) + 1
        _fail(f"expected increasing timestamps, got {t[i]:.9g} after {t[i - 1]:.9g}", p,
              raw.lines[i] if raw.lines else None, raw.t_field)
    n_repeat = int(np.sum(d == 0))
    if n_repeat:
        raw.notes.append(f"{n_repeat} repeated timestamps (left for deduplication)")
    return t, n_repeat


def _form_record(raw: _Raw, kind: str, n: int, units, rotation, direction, t, n_repeat,
                 drift) -> dict:
    """`PoseSeries.form`: what was read, what was assumed, and the candidates the file leaves
    open.  `units`, `rotation`, `direction` are what the `_*_choice` helpers returned."""
    u, u_source, (g_units, med, strength) = units
    form_name, rot_source, cands = rotation
    inv_flag, inv_source = direction
    form = {
        "format": raw.fmt,
        "kind": kind,
        "holds": INVERSE_NAME[kind] if inv_flag else CANONICAL[kind],
        "count": n,
        "units": u,
        "units_source": u_source,
        "units_guess": g_units,
        "units_guess_strength": strength,
        "median_translation_file_units": med,
        "units_candidates": [u] if u_source in ("option", "format") or strength == "clear"
        else ["m", "mm"],
        "rotation": form_name,
        "rotation_source": rot_source,
        "rotation_fields": list(raw.rot_fields),
        "rotation_candidates": [form_name] if rot_source in ("option", "format") else
        [form_name] + [c for c in cands if c != form_name],
        "rotation_alternatives": cands,
        "inverted": inv_flag,
        "inverted_source": inv_source,
        "time_field": raw.t_field,
        "times": t is not None,
        "repeated_timestamps": n_repeat,
        "names": raw.names is not None,
        "max_rotation_drift": drift,
        "notes": list(raw.notes),
    }
    form.update(raw.extra)
    return form


def _check_magnitudes(pos: np.ndarray, raw: _Raw, p: Path):
    """Finite but absurd numbers (1e300 in a position, 1e30 as an angle) are InputError, naming the
    sample's line."""
    big = np.abs(pos).max(axis=1) > _POS_LIMIT
    if np.any(big):
        i = int(np.argmax(big))
        _fail(f"expected a translation within +-{_POS_LIMIT:g} (file units), got "
              f"{np.abs(pos[i]).max():.4g}", p, raw.lines[i] if raw.lines else None)
    if raw.rot_kind == "angles":
        rot = np.abs(np.asarray(raw.rot, dtype=float)).reshape(len(pos), -1).max(axis=1)
        if np.any(rot > _ANGLE_LIMIT):
            i = int(np.argmax(rot > _ANGLE_LIMIT))
            _fail(f"expected rotation angles within +-{_ANGLE_LIMIT:g}, got {rot[i]:.4g}", p,
                  raw.lines[i] if raw.lines else None, ",".join(raw.rot_fields) or None)


def _build(raw: _Raw, p: Path, kind, units, rot_form, order, unit, rotation, inverted) -> PoseSeries:
    n = len(raw.pos)
    pos = _checked_positions(raw, p)
    rot_choice = _rotation_choice(raw, n, rot_form, rotation)
    R, drift = _rotation_matrices(raw, rot_choice[0], p)
    unit_choice = _units_choice(pos, units, raw)
    T = _poses(R, pos * UNITS[unit_choice[0]])
    direction = _direction_choice(inverted, raw)
    if direction[0]:
        T = se3.inv(T)
    t, n_repeat = _checked_times(raw, p)
    form = _form_record(raw, kind, n, unit_choice, rot_choice, direction, t, n_repeat, drift)
    return PoseSeries(T, t, raw.names, str(p), form, kind)


def _checked_positions(raw: _Raw, p: Path) -> np.ndarray:
    """The positions (n, 3) in file units, once they and the rotation field are finite and sane."""
    if len(raw.pos) == 0:
        _fail("expected at least one pose, found none", p)
    pos = _finite_array(raw.pos, p, raw.lines, "position")
    if raw.rot_kind != "matrix":
        _finite_array(raw.rot, p, raw.lines, "rotation")
    _check_magnitudes(pos, raw, p)
    return pos


def _rotation_matrices(raw: _Raw, form_name: str, p: Path):
    """(rotations (n, 3, 3), largest drift repaired) of the raw field read as `form_name`."""
    mm = _ROTATION_RE.match(form_name)
    R = _rotations(raw, mm.group(1) if not mm.group(2) else "euler", mm.group(2), mm.group(3), p)
    return _validate_rotations(R, raw, p)


def _poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def describe(series: PoseSeries) -> str:
    """A few human lines: what was read and what was assumed."""
    f = series.form
    lines = [f"{series.source}: {f['count']} {series.kind} poses, format {f['format']}",
             f"  file holds {f['holds']} -> read as {series.name} (direction: {f['inverted_source']})",
             f"  units {f['units']} ({f['units_source']}); rotation {f['rotation']} "
             f"({f['rotation_source']})"]
    if f["times"]:
        t = series.t_s
        lines.append(f"  times from '{f['time_field']}': {t[0]:.6f} .. {t[-1]:.6f} s "
                     f"({len(t)} samples)")
    if series.names:
        lines.append(f"  names: {series.names[0]} .. {series.names[-1]}")
    alt_r = [c for c in f["rotation_candidates"] if c != f["rotation"]]
    if alt_r:
        lines.append(f"  rotation form is an assumption; alternatives: {', '.join(alt_r)}")
    for note in f["notes"]:
        lines.append(f"  note: {note}")
    return "\n".join(lines)
