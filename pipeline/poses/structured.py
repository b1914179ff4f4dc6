"""JSON and YAML pose files: lists of 4x4 matrices, of records (a pose key per record, or flat
records read by the CSV column logic of pipeline.poses.columns), of 6/7-number poses, or of
[robot, camera] pairs (moveit_calibration's pose_samples.json), at the top or under a key.
Each returns a `RawPoses` in file units and file direction.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.core.fileio import load_yaml_bounded
from pipeline.core.errors import InputError
from pipeline.poses.columns import IMAGE_NAMES, TIME_NAMES, norm_header, records_to_raw
from pipeline.poses.raw import (MAX_DOCUMENT_BYTES, RawPoses, check_last_row, check_size, fail,
                                finite_array, item_places, to_float)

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
    check_size(path, len(text.encode("utf-8")), MAX_DOCUMENT_BYTES, f"a {loader.upper()} pose file")
    try:
        if loader == "json":
            return json.loads(text)
        return load_yaml_bounded(text, path)
    except InputError:
        raise
    except RecursionError:
        fail(f"expected {loader.upper()}, the document nests too deeply", path)
    except Exception as exc:  # the parsers raise their own error families
        mark = getattr(exc, "problem_mark", None)
        line = getattr(exc, "lineno", None) or (mark.line + 1 if mark is not None else None)
        fail(f"expected valid {loader.upper()} ({str(exc).splitlines()[0][:80]})", path, line)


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
            fail(f"expected a list of poses, or a mapping with one of the keys {list(_LIST_KEYS)}, "
                 f"got keys {[str(k) for k in list(doc)[:8]]}", path)
        doc = doc[key]
        fmt = f"{loader}:{key}"
    if not isinstance(doc, list) or not doc:
        fail(f"expected a non-empty list of poses, got {type(doc).__name__}", path)
    return doc, fmt


def _structured_pairs(path: Path, doc: list, kind: str, fmt: str) -> RawPoses:
    """moveit_calibration's pose_samples.json: [[T_eef_wrt_world, T_obj_wrt_sensor], ...]; robot
    poses are element 0 of each item, camera poses element 1."""
    pair_index = 0 if kind == "robot" else 1
    mats = []
    for i, item in enumerate(doc):
        if not (isinstance(item, list) and len(item) == 2 and _is_matrix(item[pair_index])):
            fail("expected a [robot 4x4, camera 4x4] pair like item 0", path, None, f"item {i}")
        mats.append(item[pair_index])
    M = _matrix_stack(path, mats)
    raw = RawPoses(f"{fmt}-pairs", M[:, :3, 3], M[:, :3, :3], "matrix", item_places(len(M)),
                   ("matrix",), "matrix", True)
    raw.notes.append(f"pair file: {kind} poses are element {pair_index} of each item")
    return raw


def _structured_matrices(path: Path, doc: list, fmt: str) -> RawPoses:
    for i, item in enumerate(doc):
        if not _is_matrix(item):
            fail("expected a 4x4 matrix like item 0", path, None, f"item {i}")
    M = _matrix_stack(path, doc)
    return RawPoses(f"{fmt}-matrices", M[:, :3, 3], M[:, :3, :3], "matrix", item_places(len(M)),
                    ("matrix",), "matrix", True)


def _structured_numbers(path: Path, doc: list, fmt: str) -> RawPoses:
    """Items of 6 (x y z + three angles, rotation vector assumed) or 7 numbers (x y z + a
    quaternion, xyzw assumed)."""
    width = len(doc[0])
    for i, item in enumerate(doc):
        if not (isinstance(item, list) and len(item) == width and all(_scalar(x) for x in item)):
            fail(f"expected {width} numbers like item 0", path, None, f"item {i}")
    A = finite_array(doc, path, None, "poses")
    if width == 6:
        return RawPoses(f"{fmt}-6", A[:, :3], A[:, 3:], "angles", item_places(len(A)),
                        ("a0", "a1", "a2"), "rotvec", False)
    return RawPoses(f"{fmt}-7", A[:, :3], A[:, 3:], "quat", item_places(len(A)),
                    ("q0", "q1", "q2", "q3"), "quat-xyzw", False)


def parse_structured(path: Path, text: str, kind: str, loader: str, time_column) -> RawPoses:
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
    fail("expected items that are 4x4 matrices, [robot, camera] pairs, records, or 6/7-number "
         "poses", path, None, "item 0")


def _matrix_stack(path, mats):
    out = []
    for i, m in enumerate(mats):
        if len(m) == 16:
            m = [m[0:4], m[4:8], m[8:12], m[12:16]]
        for r in m:
            for x in r:
                if not _scalar(x):
                    fail(f"expected a number, got {type(x).__name__} {str(x)[:30]!r}", path, None,
                         f"item {i}")
        out.append(m)
    M = finite_array(out, path, None, "matrices")
    check_last_row(path, M, item_places(len(M)))
    return M


def _is_pose_value(v) -> bool:
    return _is_matrix(v) or (isinstance(v, list) and len(v) == 6)


def _records(path, doc, kind, fmt, time_column) -> RawPoses:
    keys0 = {str(k).lower(): k for k in doc[0]}
    sided = (_CAMERA_KEYS if kind == "camera" else _ROBOT_KEYS) + _GENERIC_KEYS
    # The first pose-like key holding a pose: `t` is a generic pose key, but also a time.
    mkey = next((keys0[k] for k in sided if k in keys0 and _is_pose_value(doc[0][keys0[k]])), None)
    if mkey is not None:
        items, times, names = [], [], []
        tkey = next((keys0[k] for k in ((str(time_column).lower(),) if time_column else TIME_NAMES)
                     if k in keys0), None)
        if time_column and tkey is None:
            fail(f"expected the time key '{time_column}' named by the option", path, None,
                 time_column)
        ikey = next((keys0[k] for k in IMAGE_NAMES if k in keys0), None)
        for i, rec in enumerate(doc):
            if not isinstance(rec, dict) or mkey not in rec:
                fail(f"expected a record with key '{mkey}' like item 0", path, None, f"item {i}")
            items.append(rec[mkey])
            if tkey is not None:
                times.append(to_float(rec.get(tkey), path, None, f"item {i}.{tkey}"))
            if ikey is not None:
                names.append(Path(str(rec.get(ikey, "")).replace("\\", "/")).stem)
        if all(_is_matrix(m) for m in items):
            M = _matrix_stack(path, items)
            raw = RawPoses(f"{fmt}-records", M[:, :3, 3], M[:, :3, :3], "matrix", item_places(len(M)),
                           ("matrix",), "matrix", True)
        elif all(isinstance(m, list) and len(m) == 6 and all(_scalar(x) for x in m) for m in items):
            A = finite_array(items, path, None, str(mkey))
            raw = RawPoses(f"{fmt}-records", A[:, :3], A[:, 3:], "angles", item_places(len(A)),
                           (str(mkey),), "rotvec", False)
        else:
            fail(f"expected every '{mkey}' to be a 4x4 matrix or 6 numbers", path, None, str(mkey))
        return replace(raw, t=np.array(times) if tkey is not None else None,
                       t_field=str(tkey) if tkey is not None else None,
                       names=names if ikey is not None else None)
    # flat records: the CSV column logic on the keys
    cols = [norm_header(k) for k in doc[0]]
    orig = list(doc[0])
    data = []
    for i, rec in enumerate(doc):
        if not isinstance(rec, dict):
            fail("expected a record (mapping) like item 0", path, None, f"item {i}")
        row = []
        for k in orig:
            v = rec.get(k, "")
            if isinstance(v, (list, dict)):
                fail(f"expected a scalar, got a {type(v).__name__}", path, None, f"item {i}.{k}")
            row.append("" if v is None else str(v))
        data.append((f"item {i}", row))
    return records_to_raw(path, cols, data, f"{fmt}-records", None, time_column)


