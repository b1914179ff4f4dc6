"""What a format parser finds (`RawPoses`: still in file units and file direction), and the
checks and messages every parser shares: `fail` raises the InputError that names the file, the
line or field, and what was expected.
"""

from __future__ import annotations

import math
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
        a = np.array(values, dtype=float)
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

