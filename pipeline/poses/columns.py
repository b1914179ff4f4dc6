"""Pose files with named columns: CSV with a header (any of `timestamp|t|time|stamp`, `image`,
`x,y,z`, then `rx,ry,rz`, `qx,qy,qz,qw`, `roll,pitch,yaw`, vendor `a,b,c` (KUKA) / `w,p,r` (FANUC)
/ `q1..q4` (ABB), or 16 matrix entries `m00..m33` / `r11..r44`), the ur_rtde recording
(`timestamp,actual_TCP_pose_0..5`, capture sessions add `host_time`), and the flat records of
JSON/YAML files (pipeline.poses.structured), read by the same column logic.  Each returns a
`RawPoses` in file units and file direction; what the column names suggest (a rotation vector
for rx,ry,rz) is marked as such for the convention check.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.poses.raw import (RawPoses, as_text, check_last_row, fail, first_content_line,
                                numeric_rows, skipped_line, to_float)

TIME_NAMES = ("timestamp", "t", "time", "stamp", "t_s", "time_s", "sec", "secs", "seconds")
# The format of a ur_rtde recording (what a UR controller reports: poses in its own base frame).
UR_RTDE_FORMAT = "ur_rtde-csv"
IMAGE_NAMES = ("image", "image_name", "img", "filename", "file", "frame", "name")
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


def norm_header(h: str) -> str:
    return re.sub(r"[\s\-]+", "_", str(h).strip().strip('"').strip("'").lower())


def _sniff_delimiter(header_line: str) -> str:
    for d in (",", ";", "\t"):
        if d in header_line:
            return d
    return " "


def parse_csv(path: Path, text: str | bytes, time_column: str | None = None,
              whole_columns: bool = True) -> RawPoses:
    """A text file with a header line (`text`: its text, or its ASCII bytes); times from
    `time_column` (by the option) or the first column named like a time.  Comment lines
    (TUM-style '# timestamp tx ...') are skipped.

    Whole columns first (`pipeline.poses.raw.numeric_rows`: a file of plain numeric rows, read
    in one call); any file that path does not take whole goes row by row, which names the first
    bad line and field (alone with `whole_columns=False`)."""
    fast = _parse_csv_columns(path, text, time_column) if whole_columns else None
    if fast is not None:
        return fast
    text = as_text(text)
    body_lines = text.splitlines()
    start = 0
    while start < len(body_lines) and skipped_line(body_lines[start]):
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
        fail(f"expected CSV, got a malformed line ({exc})", path)
    rows = [(no, [c.strip() for c in r]) for no, r in rows
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    header_no, header = rows[0]
    cols = [norm_header(h) for h in header]
    if len(set(cols)) != len(cols):
        dup = next(c for c in cols if cols.count(c) > 1)
        fail(f"expected unique column names, '{dup}' appears twice", path, header_no, dup)
    data = rows[1:]
    if not data:
        fail("expected data lines after the header, found none", path, header_no)
    return records_to_raw(path, cols, data, "csv", header_no, time_column)


def _parse_csv_columns(path: Path, text: str | bytes, time_column) -> RawPoses | None:
    """`parse_csv` on whole columns, or None where the row-by-row reader must decide: a header
    of plain names (no quotes, each once), no image-name column (its names are strings), and
    data `numeric_rows` reads whole, each row as wide as the header."""
    first = first_content_line(text)
    if first is None or first[3] is None or '"' in first[1]:
        return None
    header_no, line, _, body_at = first
    delim = _sniff_delimiter(line)
    cells = line.split() if delim == " " else line.split(delim)
    cols = [norm_header(h) for h in cells]
    if not cols or len(set(cols)) != len(cols) or any(n in cols for n in IMAGE_NAMES):
        return None
    table = numeric_rows(text, body_at, None if delim == " " else delim, len(cols))
    if table is None:
        return None
    c = _TableColumns(path, cols, table, header_no + 1)
    return _raw_from_columns(c, "csv", header_no, time_column)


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
        out = []
        for no, r in self.data:
            if k >= len(r):
                fail(f"expected a value (the row has {len(r)} of {len(self.cols)} columns)",
                     self.path, no, name)
            if isinstance(r[k], str) and r[k] == "":
                fail("expected a value, found an empty field", self.path, no, name)
            out.append(to_float(r[k], self.path, no, name) if conv_float else str(r[k]))
        return out

    def floats(self, names) -> np.ndarray:
        """(n, len(names)) float array of the named columns."""
        return np.array([self.values(c) for c in names], dtype=float).T


class _TableColumns(_Columns):
    """`_Columns` over a float table that `numeric_rows` read whole: row k is file line
    `first_line + k`, every value already checked (a number, finite, in every column)."""

    def __init__(self, path, cols, table: np.ndarray, first_line: int):
        self.path, self.cols, self.table = path, cols, table
        self.idx = {c: k for k, c in enumerate(cols)}
        self.nos = range(first_line, first_line + len(table))

    def values(self, name, conv_float=True) -> np.ndarray:
        if not conv_float:      # parse_csv leaves files with a name column to the row reader
            raise TypeError("a numeric table holds no strings")
        return self.table[:, self.idx[name]]

    def floats(self, names) -> np.ndarray:
        """The named columns; a view of the table where they are side by side (x,y,z, rx,ry,rz
        mostly are), else a copy."""
        ks = [self.idx[c] for c in names]
        if ks == list(range(ks[0], ks[0] + len(ks))):
            return self.table[:, ks[0]:ks[0] + len(ks)]
        return self.table[:, ks]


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
    check_last_row(c.path, M, c.nos)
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
    fail("expected rotation columns rx,ry,rz (rotation vector), qx,qy,qz,qw, roll,pitch,yaw "
         f"or matrix entries, found columns {cols}", c.path, header_no)


def _time_from_columns(c: _Columns, time_column, header_no):
    """(times or None, the column they came from): the option's column, else the first of
    `TIME_NAMES` present."""
    tcol = norm_header(time_column) if time_column else None
    if tcol:
        if tcol not in c.idx:
            fail(f"expected the time column '{time_column}' named by the option, found columns "
                 f"{c.cols}", c.path, header_no, time_column)
        t_field = tcol
    else:
        t_field = next((n for n in TIME_NAMES if n in c.idx), None)
    if not t_field:
        return None, None
    return np.array(c.values(t_field), dtype=float), t_field


def _names_from_columns(c: _Columns):
    """Image stems from the first of `IMAGE_NAMES` present, or None."""
    img = next((n for n in IMAGE_NAMES if n in c.idx), None)
    if not img:
        return None
    names = [Path(v.replace("\\", "/")).stem if v else v for v in c.values(img, conv_float=False)]
    for no, nm in zip(c.nos, names):
        if not nm:
            fail("expected an image name", c.path, no, img)
    return names


def records_to_raw(path, cols, data, fmt, header_no=None, time_column=None) -> RawPoses:
    """Column names + rows of strings/numbers -> RawPoses (CSV, and JSON/YAML flat records)."""
    for no, r in data:
        if len(r) > len(cols):
            fail(f"expected {len(cols)} values as in the header, got {len(r)}", path, no)
    return _raw_from_columns(_Columns(path, cols, data), fmt, header_no, time_column)


def _raw_from_columns(c: _Columns, fmt, header_no, time_column) -> RawPoses:
    path, cols = c.path, c.cols
    is_rtde = "actual_tcp_pose_0" in cols
    if is_rtde:
        fmt = UR_RTDE_FORMAT
    pos_set = _find_set(cols, _POS_SETS)
    notes = []
    found = _matrix_from_columns(c)
    if found is None:
        if pos_set is None:
            fail("expected position columns x,y,z (or tx,ty,tz, actual_TCP_pose_0..2, or 16 matrix "
                 f"entries m00..m33), found columns {cols}", path, header_no)
        found = c.floats(pos_set), _rotation_from_columns(c, is_rtde, header_no, notes)
    pos, rf = found
    t, t_field = _time_from_columns(c, time_column, header_no)
    raw = RawPoses(fmt, pos, rf.rot, rf.kind, c.nos, rf.fields, rf.default, rf.stated, t=t,
                   t_field=t_field, names=_names_from_columns(c),
                   units=_units_from_columns(pos_set, is_rtde), notes=notes)
    raw.extra["columns"] = cols
    if "host_time" in c.idx:
        raw.extra["time_columns_available"] = [n for n in ("timestamp", "host_time") if n in c.idx]
    return raw
