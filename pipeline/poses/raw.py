"""What a format parser finds (`RawPoses`: still in file units and file direction), and the
checks and messages every parser shares: `fail` raises the InputError that names the file, the
line or field, and what was expected.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError

# Resource bounds, checked before parsing.  A text pose log of 128 MiB is about 45 minutes of a
# 500 Hz controller at 100 bytes a row, and takes minutes to read; a JSON or YAML pose list (held
# whole in memory, about 50 times its size; YAML parsed by the pure-Python loader, whose depth
# limit is an error and not a crash) of 16 MiB is some 80000 poses; an .npz's arrays, unpacked, as
# large as a log.
MAX_POSE_FILE_BYTES = 128 << 20
MAX_DOCUMENT_BYTES = 16 << 20


@dataclass(frozen=True)
class RawPoses:
    """What a format parser found, still in file units and file direction (`notes` collects what
    the reading repaired or assumed on the way)."""

    fmt: str
    pos: np.ndarray                       # (n, 3) file units
    rot: np.ndarray                       # (n, 3) angles, (n, 4) quaternion, or (n, 3, 3) matrix
    rot_kind: str                         # 'matrix' | 'angles' | 'quat'
    lines: Sequence                       # each sample's file line, or "item k" (for messages)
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


def fail(msg, path, line=None, fld=None):
    """Raise InputError.  `line` is a file line (int) or, for forms without lines, a sample's
    place (str: "item 3", a folder's file name), which is then named as (part of) the field."""
    if isinstance(line, str):
        line, fld = None, line if fld is None else f"{line}.{fld}"
    raise InputError(msg, path=str(path), line=line, field=fld)


def item_places(n: int) -> list[str]:
    """Where the samples of a form without lines are (JSON, YAML, npz): "item 0", "item 1", ..."""
    return [f"item {i}" for i in range(n)]


def to_float(text, path, line, fld):
    try:
        v = float(str(text).strip())
    except (TypeError, ValueError, OverflowError):
        fail(f"expected a number, got '{str(text)[:40]}'", path, line, fld)
    if not math.isfinite(v):
        fail(f"expected a finite number, got '{str(text)[:40]}'", path, line, fld)
    return v


def finite_array(values, path, lines, what):
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError, OverflowError):
        fail(f"expected numbers for {what}", path)
    if a.size and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0][0] if a.ndim else 0
        fail(f"expected finite numbers for {what}, got NaN or infinity", path,
             lines[int(bad)] if lines and bad < len(lines) else None)
    return a


def check_size(path: Path, size: int, limit: int, what: str = "a pose file") -> None:
    if size > limit:
        fail(f"expected {what} of at most {limit >> 20} MiB, got {size / 2**20:.0f} MiB", path)


def check_last_row(path, M, nos):
    dev = np.abs(M[:, 3, :] - [0, 0, 0, 1]).max(axis=1)
    if np.any(dev > 1e-6):
        i = int(np.argmax(dev > 1e-6))
        fail(f"expected the last matrix row 0 0 0 1, got {M[i, 3].tolist()}", path, nos[i])



# Characters that `str.splitlines` takes as line breaks besides "\n" (and "\r\n"): a body
# holding one is left to the row-by-row readers, whose line numbers follow splitlines.
OTHER_LINE_BREAKS = ("\x0b", "\x0c", "\x1c", "\x1d", "\x1e")


def skipped_line(line: str) -> bool:
    """A blank or comment line (`#`, `%`, `//`), which no text reader takes as data."""
    s = line.strip()
    return not s or s.startswith(("#", "%", "//"))


def first_content_line(text: str):
    """`(line number, line, its offset, the next line's offset)` of the first line of `text` that
    is not `skipped_line`, the last offset None where it is the last line; None for a text of skipped
    lines only.  Found without splitting the whole text, and None too where the lines before it
    break on anything but "\\n" (the row readers then decide, on `str.splitlines`' lines)."""
    pos, no = 0, 0
    while pos <= len(text):
        end = text.find("\n", pos)
        line = text[pos:] if end < 0 else text[pos:end]
        no += 1
        if "\r" in line.rstrip("\r") or any(c in line for c in OTHER_LINE_BREAKS):
            return None
        if not skipped_line(line):
            return no, line, pos, (None if end < 0 else end + 1)
        if end < 0:
            return None
        pos = end + 1
    return None


def numeric_rows(text: str, start: int, delimiter: str | None, width: int | None = None,
                 data: bytes | None = None):
    """The whole-column reader: every line of `text[start:]` parsed as `width` numbers (any
    width when None) split by `delimiter` (None: runs of whitespace), by numpy's C reader in one
    call; `(n, width)` float array, or None when any line is not such a row of finite numbers.

    None hands the text to the row-by-row reader, which names the first bad line and field in
    its own words: this path only takes files it can read whole, with each row on its own line
    (a blank, comment or quoted line, or a row of another width, sends the file there: loadtxt
    fails on it or its row count differs), so its rows are the row-by-row reader's, line for
    line.  A 100 MB ur_rtde log parses in ~0.4 s here against ~10 s row by row (`handeye bench
    io`).  `data`: the bytes `text` was decoded from, parsed instead of encoding the text again
    where they are the same characters (an ASCII file: as many bytes as characters).
    """
    end = len(text)
    while end > start and text[end - 1].isspace():
        end -= 1
    if end <= start or any(c in text for c in OTHER_LINE_BREAKS):
        return None
    if "\r" in text and text.count("\r") != text.count("\r\n"):
        return None
    if data is None or len(data) != len(text):
        try:
            data = text.encode("ascii")     # a non-ASCII character is never part of a number
        except UnicodeEncodeError:
            return None
    n_lines = data.count(b"\n", start, end) + 1
    src = io.BytesIO(data)
    src.seek(start)
    try:
        A = np.loadtxt(src, delimiter=delimiter, dtype=float, comments=None, ndmin=2)
    except ValueError:      # a field that is not a number, or rows of different widths
        return None
    # loadtxt skips blank lines: then its rows are not the file's lines one for one.
    if A.shape[0] != n_lines or (width is not None and A.shape[1] != width):
        return None
    if not np.isfinite(A).all():
        return None
    return A
