"""Pose files in, a typed series out: robot `RobotPoses.T_base_tcp`, camera
`CameraPoses.T_cam_board` (pipeline.poses.records), metres; `read_poses` picks the parser by the
file's form and `pipeline.poses.interpret` turns what it found into the series and its `PoseForm`.

Formats (docs/pose-formats.md; an example of each in fixtures/poses/), one parser module each:
headerless text (pipeline.poses.text: rows of 6, 7, 12 or 16 numbers, TUM, stacked 4x4 matrices,
Tabb's `robot_cali.txt`, UR `p[...]` lines), CSV with a header and the ur_rtde recording
(pipeline.poses.columns), JSON/YAML (pipeline.poses.structured), `.npz` (pipeline.poses.npz), and
here a folder of one-pose files (pose_000.txt ..., boardpose_000.npz ...).  Every other form
(millimetres, rotation vectors, labelled quaternions, Euler angles with a stated order, inverted
poses) exists only in the files and is converted once; `form` records what was read and what was
*assumed*, so the convention check (pipeline.poses.conventions) can try the alternatives.

Every malformed input ends in `InputError` naming the file, the line or field, and what was
expected; no other exception escapes a reader (fuzzed in tests/test_poses_io.py; the bad files in
fixtures/bad/ each list the message they give).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError
from pipeline.poses.columns import norm_header, parse_csv
from pipeline.poses.interpret import (build_series, checked_positions, checked_times,
                                      parse_rotation_option, pose_matrices, units_choice)
from pipeline.poses.npz import parse_npz
from pipeline.poses.raw import RawPoses, as_text, fail
from pipeline.poses.records import KINDS, UNITS, PoseSeries
from pipeline.poses.structured import parse_structured
from pipeline.poses.text import parse_text, read_pose_source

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


def _parse_folder(path: Path, kind: str, time_column) -> RawPoses:
    files = _folder_files(path, kind)
    if not files:
        fail(f"expected {kind} pose files in the folder (pose_*.txt for robot poses, *.npz or "
             f"board*.txt for camera poses), found none", path)
    parts = []
    for f in files:
        raw = _parse_file(f, kind, time_column)
        if len(raw.pos) != 1:
            fail(f"expected one pose per file in a pose folder, got {len(raw.pos)}", f)
        parts.append(raw)
    kinds = {p.rot_kind for p in parts}
    if len(kinds) != 1:
        fail(f"expected every file in the folder in one form, found {sorted(kinds)}", path)
    p0 = parts[0]
    raw = RawPoses(f"folder[{p0.fmt}]", np.concatenate([p.pos for p in parts]),
                   np.concatenate([p.rot for p in parts]), p0.rot_kind, [f.name for f in files],
                   p0.rot_fields, p0.rot_default, p0.rot_stated, units=p0.units,
                   names=[f.stem for f in files])
    raw.extra["files"] = [f.name for f in files]
    return raw


# -------------------------------------------------------------------------------- dispatch, build

def _parse_file(path: Path, kind: str, time_column) -> RawPoses:
    suf = path.suffix.lower()
    if suf == ".npz":
        return parse_npz(path)
    text = read_pose_source(path)          # an ASCII file's bytes, else its text
    head = re.sub(r"\s+", "", as_text(text[:64]))
    if suf == ".json" or (suf not in (".yaml", ".yml") and head.startswith(("{", "[[", "[{"))):
        return parse_structured(path, as_text(text), kind, "json", time_column)
    if suf in (".yaml", ".yml"):
        return parse_structured(path, as_text(text), kind, "yaml", time_column)
    raw = parse_text(path, text)
    if time_column and raw.t_field != norm_header(time_column):
        if raw.fmt in ("csv", "ur_rtde-csv"):
            raw = parse_csv(path, text, time_column)
        else:
            fail(f"the option names the time column '{time_column}' but this {raw.fmt} file has "
                 "no named columns", path, None, time_column)
    return raw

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
    rot_form, _, _ = parse_rotation_option(rotation, p)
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
        return build_series(raw, p, kind, units, rot_form, rotation, inverted)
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
    rotation=form, inverted=False, time_column=time_column)` holds (not inverted); a form it would refuse
    (InputError) is left out, and so is every form when the file does not parse."""
    p = Path(path)
    if not (p.is_dir() or p.is_file()):
        return {}
    try:
        raw = _parse_folder(p, kind, time_column) if p.is_dir() else \
            _parse_file(p, kind, time_column)
        # what build_series refuses whatever the rotation form, checked once
        pos = checked_positions(raw, p)
        checked_times(raw, p)
        scale = UNITS[units if units is not None else units_choice(pos, None, raw)[0]]
    except (InputError, *_PARSE_ERRORS):
        return {}
    out = {}
    for form in forms:
        try:
            parse_rotation_option(form, p)
            T = pose_matrices(raw, form, pos, scale, p)[0]
        except (InputError, *_PARSE_ERRORS):
            continue
        if np.all(np.isfinite(T)):
            out[form] = T
    return out


def describe(series: PoseSeries) -> str:
    """A few human lines: what was read and what was assumed."""
    f = series.form
    lines = [f"{series.source}: {f.count} {series.kind} poses, format {f.format}",
             f"  file holds {f.holds} -> read as {series.name} (direction: {f.inverted_source})",
             f"  units {f.units} ({f.units_source}); rotation {f.rotation} ({f.rotation_source})"]
    if f.times:
        t = series.t_s
        lines.append(f"  times from '{f.time_field}': {t[0]:.6f} .. {t[-1]:.6f} s "
                     f"({len(t)} samples)")
    if series.names:
        lines.append(f"  names: {series.names[0]} .. {series.names[-1]}")
    alt_r = [c for c in f.rotation_candidates if c != f.rotation]
    if alt_r:
        lines.append(f"  rotation form is an assumption; alternatives: {', '.join(alt_r)}")
    for note in f.notes:
        lines.append(f"  note: {note}")
    return "\n".join(lines)
