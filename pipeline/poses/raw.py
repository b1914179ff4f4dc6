"""What a format parser finds (`RawPoses`: still in file units and file direction), and the
checks and messages every parser shares: `fail` raises the InputError that names the file, the
line or field, and what was expected.
"""

from __future__ import annotations

import io
import math
import warnings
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
    if a.size and not all_finite(a):
        bad = np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0][0] if a.ndim else 0
        fail(f"expected finite numbers for {what}, got NaN or infinity", path,
             lines[int(bad)] if lines and bad < len(lines) else None)
    return a


def all_finite(a: np.ndarray) -> bool:
    """Every entry finite.  A sum is finite exactly when every entry is, short of overflow, which
    the full test then settles: no mask as large as the array (a long log's poses hold 16M)."""
    with np.errstate(over="ignore", invalid="ignore"):      # the sum's own overflow or inf - inf
        total = a.sum()
    return bool(np.isfinite(total) or np.isfinite(a).all())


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


def as_text(text: str | bytes) -> str:
    """A file's contents as text: given as its text, or as its bytes where they are ASCII
    (pipeline.poses.text.read_pose_source), decoded here."""
    return text if isinstance(text, str) else text.decode("ascii")


def holds(text: str | bytes, chars: str) -> bool:
    """`chars in text` for a file's text or its ASCII bytes."""
    return (chars if isinstance(text, str) else chars.encode("ascii")) in text


def first_content_line(text: str | bytes):
    """`(line number, line, its offset, the next line's offset)` of the first line of `text` (or
    of its ASCII bytes) that is not `skipped_line`, the last offset None where it is the last line;
    None for a text of skipped lines only.  Found without splitting the whole text, and None too
    where the lines before it break on anything but "\\n" (the row readers then decide, on
    `str.splitlines`' lines)."""
    newline = "\n" if isinstance(text, str) else b"\n"
    pos, no = 0, 0
    while pos <= len(text):
        end = text.find(newline, pos)
        line = as_text(text[pos:] if end < 0 else text[pos:end])
        no += 1
        if "\r" in line.rstrip("\r") or any(c in line for c in OTHER_LINE_BREAKS):
            return None
        if not skipped_line(line):
            return no, line, pos, (None if end < 0 else end + 1)
        if end < 0:
            return None
        pos = end + 1
    return None


def numeric_rows(text: str | bytes, start: int, delimiter: str | None, width: int | None = None):
    """The whole-column reader: every line of `text[start:]` parsed as `width` numbers (any
    width when None) split by `delimiter` (None: runs of whitespace), by numpy's C reader in one
    call; `(n, width)` float array, or None when any line is not such a row of finite numbers.
    `text`: a file's text, or its bytes where they are ASCII (parsed as they are: no text made,
    and none encoded again).

    None hands the text to the row-by-row reader, which names the first bad line and field in
    its own words: this path only takes files it can read whole, with each row on its own line
    (a blank, comment or quoted line, or a row of another width, sends the file there: loadtxt
    fails on it or its row count differs), so its rows are the row-by-row reader's, line for
    line.  A 100 MB ur_rtde log parses in ~0.4 s here against ~10 s row by row (`handeye bench
    io`).
    """
    if isinstance(text, bytes):
        data = text
    else:
        try:
            data = text.encode("ascii")     # a non-ASCII character is never part of a number
        except UnicodeEncodeError:
            return None
    end = len(data)
    while end > start and chr(data[end - 1]).isspace():
        end -= 1
    if end <= start or any(c.encode("ascii") in data for c in OTHER_LINE_BREAKS):
        return None
    if b"\r" in data and data.count(b"\r") != data.count(b"\r\n"):
        return None
    n_lines = data.count(b"\n", start, end) + 1
    src = io.BytesIO(data)
    src.seek(start)
    try:
        with warnings.catch_warnings():
            # the blank line it warns of sends the file to the row reader (the row count below)
            warnings.filterwarnings("ignore", "Input line", UserWarning)
            # max_rows: the table is allocated once at its size instead of grown row by row
            A = np.loadtxt(src, delimiter=delimiter, dtype=float, comments=None, ndmin=2,
                           max_rows=n_lines)
    except ValueError:      # a field that is not a number, or rows of different widths
        return None
    # loadtxt skips blank lines: then its rows are not the file's lines one for one.
    if A.shape[0] != n_lines or (width is not None and A.shape[1] != width):
        return None
    if not all_finite(A):
        return None
    return A
