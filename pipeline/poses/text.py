"""Text pose files without a header: rows of 6 (x y z rx ry rz), 7 (x y z + quaternion), 8 (TUM
`t tx ty tz qx qy qz qw`), 12 or 16 numbers, stacked 4x4 matrices (RoboDK style), the Tabb
`robot_cali.txt` form (a count line, then N 4x4 matrices), and UR `p[x, y, z, rx, ry, rz]` lines.
A text file whose first line is not numbers goes to the header reader (pipeline.poses.columns).
Each parser returns a `RawPoses` in file units and file direction.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipeline.poses.columns import parse_csv
from pipeline.poses.raw import (MAX_POSE_FILE_BYTES, RawPoses, as_text, check_last_row,
                                check_size, fail, first_content_line, holds, numeric_rows,
                                to_float)


def read_text(path: Path) -> str:
    return as_text(read_pose_source(path))


def read_pose_source(path: Path) -> str | bytes:
    """A text pose file's contents: its bytes where they are ASCII (a robot log mostly is: the
    parsers read them as they are and make the text, as large again, only to read row by row),
    else its text."""
    try:
        check_size(path, path.stat().st_size, MAX_POSE_FILE_BYTES)
        data = path.read_bytes()
    except OSError as exc:
        fail(f"cannot read the file ({exc.strerror or exc})", path)
    if b"\x00" in data:
        fail("expected a text file, found binary data (NUL bytes)", path)
    if data.isascii():
        return data
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        fail(f"expected UTF-8 text, got an undecodable byte at offset {exc.start}", path)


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


def parse_text(path: Path, text: str | bytes, whole_columns: bool = True) -> RawPoses:
    """A headerless text file (or, by its first line, one with a header: `parse_csv`); `text` is
    its text or its ASCII bytes (`read_pose_source`).  `whole_columns=False` reads it row by row
    only (the reader every file falls back on; the tests and `handeye bench io` compare the two)."""
    first = first_content_line(text) if whole_columns else None
    if first is not None:
        # Decided on the first line alone, without splitting the whole text into lines: a header
        # line goes to the column reader, rows of numbers are read whole where they can be.
        first_no, line, at, _ = first
        s = line.strip()
        if not s.lower().startswith("p[") and not all(_is_number(t) for t in _split_numbers(s)):
            return parse_csv(path, text)
        if not holds(text, "[") and not holds(text, "]"):
            delim = "," if "," in s else ";" if ";" in s else None
            A = numeric_rows(text, at, delim)
            if A is not None:
                return _rows_to_raw(path, A, range(first_no, first_no + len(A)))
    text = as_text(text)
    lines = _content_lines(text)
    if not lines:
        fail("expected pose data, found an empty file", path)
    first_no, first = lines[0]
    toks = _split_numbers(first)
    if first.lower().lstrip().startswith("p["):
        return _parse_ur_literals(path, lines)
    if not all(_is_number(t) for t in toks):
        return parse_csv(path, text, whole_columns=whole_columns)
    rows = []
    for no, s in lines:
        vals = _split_numbers(s)
        rows.append((no, [to_float(v, path, no, f"column {k + 1}") for k, v in enumerate(vals)]))
    widths = {len(r) for _, r in rows}
    # Tabb: a count line, then that many 4x4 matrices.
    if len(rows[0][1]) == 1 and len(rows) > 1 and all(len(r) == 4 for _, r in rows[1:]):
        n = rows[0][1][0]
        if n != int(n) or n < 1:
            fail(f"expected a positive pose count on the first line, got {n}", path, rows[0][0])
        n = int(n)
        if len(rows) - 1 != 4 * n:
            fail(f"the first line announces {n} matrices (expected {4 * n} rows of 4 numbers), "
                 f"found {len(rows) - 1} rows", path, rows[-1][0])
        return _matrices_from_rows(path, np.array([r for _, r in rows[1:]], dtype=float),
                                   [no for no, _ in rows[1:]], "tabb-count-4x4")
    if len(widths) != 1:
        for no, r in rows:
            if len(r) != len(rows[0][1]):
                fail(f"expected {len(rows[0][1])} numbers as on the first data line, got {len(r)}",
                     path, no)
    return _rows_to_raw(path, np.array([r for _, r in rows], dtype=float), [no for no, _ in rows])


def _rows_to_raw(path, A, nos) -> RawPoses:
    """Rows of one width (A (n, w), each row's file line in `nos`) -> RawPoses by that width."""
    w = A.shape[1]
    if w == 4:
        if len(A) % 4:
            fail(f"expected 4x4 matrices (a multiple of 4 rows of 4 numbers), found {len(A)} rows",
                 path, nos[-1])
        return _matrices_from_rows(path, A, nos, "matrix-4x4-text")
    if w == 8:      # TUM: t tx ty tz qx qy qz qw
        return RawPoses("tum", A[:, 1:4], A[:, 4:8], "quat", nos, ("qx", "qy", "qz", "qw"),
                        "quat-xyzw", True, t=A[:, 0], t_field="column 1 (TUM time)")
    if w == 7:      # x y z + quaternion of unstated order
        return RawPoses("rows-7", A[:, :3], A[:, 3:7], "quat", nos, ("q0", "q1", "q2", "q3"),
                        "quat-xyzw", False)
    if w == 6:      # x y z + three angles (UR style by default)
        return RawPoses("rows-6", A[:, :3], A[:, 3:6], "angles", nos, ("a0", "a1", "a2"), "rotvec", False)
    if w in (12, 16):
        M = np.zeros((len(A), 4, 4))
        M[:, :3, :] = A[:, :12].reshape(-1, 3, 4)
        M[:, 3, :] = A[:, 12:16] if w == 16 else [0, 0, 0, 1]
        check_last_row(path, M, nos)
        return RawPoses(f"rows-{w}", M[:, :3, 3], M[:, :3, :3], "matrix", nos, ("matrix",), "matrix",
                        True)
    fail(f"expected rows of 4 (matrix), 6 (x y z rx ry rz), 7 (x y z + quaternion), 8 (TUM), 12 "
         f"or 16 numbers, or a header line, got {w} numbers", path, nos[0])


def _matrices_from_rows(path, A, nos, fmt) -> RawPoses:
    """Stacked 4x4 matrices from rows of 4 numbers (A (4k, 4), each row's line in `nos`)."""
    M = A.reshape(-1, 4, 4)
    check_last_row(path, M, nos[3::4])
    return RawPoses(fmt, M[:, :3, 3], M[:, :3, :3], "matrix", nos[0::4], ("matrix",), "matrix", True)


def _parse_ur_literals(path, lines) -> RawPoses:
    vals, nos = [], []
    for no, s in lines:
        m = re.match(r"^\s*p?\s*\[(.*)\]\s*$", s)
        parts = m.group(1).split(",") if m else []
        if len(parts) != 6:
            fail(f"expected a UR pose 'p[x, y, z, rx, ry, rz]', got '{s[:60]}'", path, no)
        vals.append([to_float(p.strip(), path, no, f"element {k + 1}")
                     for k, p in enumerate(parts)])
        nos.append(no)
    A = np.array(vals)
    return RawPoses("ur-literal", A[:, :3], A[:, 3:], "angles", nos, ("rx", "ry", "rz"), "rotvec", True,
                    units="m")


