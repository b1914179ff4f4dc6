"""Pose readers: every format against seeded ground truth, the datasets' published facts, precise
error messages, and hypothesis fuzzing (only InputError may escape a reader)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.poses.interpret import guess_units
from pipeline.poses.readers import describe, read_poses
from pipeline.poses.records import PoseForm, RobotPoses

from fixtures.datasets import need_dataset


def _truth(n=6, seed=0, scale=0.5):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.uniform(-scale, scale, (n, 3)) + [0.3, 0.0, 0.4]
    return se3.make_T(R, t)


def _close(T1, T2, tol=1e-9):
    assert T1.shape == T2.shape
    assert np.max(se3.rotation_error_deg(T1, T2)) < tol * 1e3
    assert np.max(se3.translation_error_mm(T1, T2)) < tol * 1e3


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------ formats (truth)

def test_csv_rotvec_with_image_and_timestamp(tmp_path):
    T = _truth()
    rv = se3.rotvec_from_T(T)
    lines = ["image,timestamp,x,y,z,rx,ry,rz"]
    for i in range(len(T)):
        lines.append(f"img_{i:03d}.png,{0.1 * i:.3f}," + ",".join(f"{v:.17g}" for v in
                                                               [*T[i, :3, 3], *rv[i]]))
    s = read_poses(_write(tmp_path, "robot.csv", "\n".join(lines)), "robot")
    _close(s.T_base_tcp, T)
    assert s.names == [f"img_{i:03d}" for i in range(len(T))]
    assert np.allclose(s.t_s, 0.1 * np.arange(len(T)))
    assert s.form.units == "m" and s.form.units_source.startswith("guess")
    assert s.form.rotation == "rotvec" and s.form.rotation_source == "columns"
    assert s.form.holds == "T_base_tcp" and s.form.inverted_source == "default"


@pytest.mark.parametrize("order", ["qx,qy,qz,qw", "qw,qx,qy,qz"])
def test_csv_quaternion_columns_by_name_mm(tmp_path, order):
    T = _truth(seed=1)
    q = se3.quat_xyzw_from_T(T)
    cols = order.split(",")
    qi = {"qx": 0, "qy": 1, "qz": 2, "qw": 3}
    lines = ["x;y;z;" + ";".join(cols)]
    for i in range(len(T)):
        lines.append(";".join(f"{v:.17g}" for v in [*(1000 * T[i, :3, 3]),
                                                     *(q[i, qi[c]] for c in cols)]))
    s = read_poses(_write(tmp_path, "p.csv", "\n".join(lines)), "robot")
    assert s.form.units == "mm"          # guessed from magnitudes: median |t| ~ 500
    _close(s.T_base_tcp, T)


def test_csv_euler_with_stated_order(tmp_path):
    T = _truth(seed=2)
    rpy = Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX", degrees=True)[:, ::-1]  # roll,pitch,yaw
    lines = ["x,y,z,roll,pitch,yaw"] + [",".join(f"{v:.17g}" for v in [*T[i, :3, 3], *rpy[i]])
                                        for i in range(len(T))]
    p = _write(tmp_path, "rpy.csv", "\n".join(lines))
    s = read_poses(p, "robot", rotation="euler-xyz-deg")
    _close(s.T_base_tcp, T)
    assert s.form.rotation_source == "option"
    # Without the order the reader assumes and lists the alternatives for the convention check.
    s2 = read_poses(p, "robot")
    assert s2.form.rotation_source == "assumed"
    assert "euler-xyz-deg" in s2.form.rotation_candidates


def test_csv_16_matrix_entries_and_inverted(tmp_path):
    T = _truth(seed=3)
    Ti = se3.inv(T)
    names = [f"m{i}{j}" for i in range(4) for j in range(4)]
    lines = [",".join(names)] + [",".join(f"{v:.17g}" for v in Ti[k].ravel()) for k in range(len(T))]
    s = read_poses(_write(tmp_path, "m.csv", "\n".join(lines)), "robot", inverted=True)
    _close(s.T_base_tcp, T)
    assert s.form.holds == "T_tcp_base"


def test_tum_lines(tmp_path):
    T = _truth(seed=4)
    q = se3.quat_xyzw_from_T(T)
    lines = ["# timestamp tx ty tz qx qy qz qw"] + [
        " ".join(f"{v:.17g}" for v in [1.5 + i, *T[i, :3, 3], *q[i]]) for i in range(len(T))]
    s = read_poses(_write(tmp_path, "traj.txt", "\n".join(lines)), "camera")
    _close(s.T_cam_board, T)
    assert s.form.format == "tum" and np.allclose(s.t_s, 1.5 + np.arange(len(T)))


def test_ur_rtde_recording_with_host_time(tmp_path):
    T = _truth(seed=5)
    ur = se3.ur_pose_from_T(T)
    head = "timestamp,host_time," + ",".join(f"actual_TCP_pose_{k}" for k in range(6)) + \
           ",actual_q_0"
    lines = [head] + [f"{0.008 * i:.3f},{100 + 0.008 * i:.3f}," + ",".join(
        f"{v:.17g}" for v in ur[i]) + ",0.1" for i in range(len(T))]
    p = _write(tmp_path, "robot.csv", "\n".join(lines))
    s = read_poses(p, "robot")
    _close(s.T_base_tcp, T)
    assert s.form.format == "ur_rtde-csv" and s.form.units_source == "format"
    assert s.form.rotation_source == "format" and s.t_s[1] == pytest.approx(0.008)
    s2 = read_poses(p, "robot", time_column="host_time")
    assert s2.t_s[0] == pytest.approx(100.0) and s2.form.time_field == "host_time"


def test_json_yaml_matrices_records_and_pairs(tmp_path):
    T = _truth(seed=6)
    C = _truth(seed=7)
    p = _write(tmp_path, "m.json", json.dumps(T.tolist()))
    _close(read_poses(p).T_base_tcp, T)
    p = _write(tmp_path, "m.yaml", yaml.safe_dump({"poses": T.tolist()}))
    _close(read_poses(p).T_base_tcp, T)
    recs = [{"image": f"a{i}.png", "t": float(i), "T_base_tcp": T[i].tolist()} for i in range(len(T))]
    s = read_poses(_write(tmp_path, "r.json", json.dumps(recs)))
    _close(s.T_base_tcp, T)
    assert s.names[2] == "a2" and s.t_s[3] == 3.0
    flat = [{"x": float(T[i, 0, 3]), "y": float(T[i, 1, 3]), "z": float(T[i, 2, 3]),
             "qx": q[0], "qy": q[1], "qz": q[2], "qw": q[3]}
            for i, q in enumerate(se3.quat_xyzw_from_T(T).tolist())]
    _close(read_poses(_write(tmp_path, "f.yaml", yaml.safe_dump(flat))).T_base_tcp, T)
    pairs = [[T[i].tolist(), C[i].tolist()] for i in range(len(T))]
    p = _write(tmp_path, "pairs.json", json.dumps(pairs))
    _close(read_poses(p, "robot").T_base_tcp, T)
    _close(read_poses(p, "camera").T_cam_board, C)


def test_text_matrices_tabb_form_and_folder(tmp_path):
    T = _truth(seed=8)
    mm = T.copy()
    mm[:, :3, 3] *= 1000
    block = "\n\n".join("\n".join(" ".join(f"{v:.12f}" for v in row) for row in M) for M in mm)
    s = read_poses(_write(tmp_path, "stack.txt", block))
    _close(s.T_base_tcp, T, 1e-9)
    assert s.form.units == "mm"
    s = read_poses(_write(tmp_path, "robot_cali.txt", f"{len(T)}\n" + block))
    assert s.form.format == "tabb-count-4x4"
    _close(s.T_base_tcp, T)
    folder = tmp_path / "poses"
    folder.mkdir()
    C = _truth(seed=9, scale=0.1)
    for i in range(len(T)):
        (folder / f"pose_{i:03d}.txt").write_text(
            "\n".join(" ".join(f"{v:.12f}" for v in row) for row in mm[i]))
        np.savez(folder / f"boardpose_{i:03d}.npz", rvec=se3.rotvec_from_T(C[i]).reshape(3, 1),
                 tvec=C[i, :3, 3].reshape(3, 1))
    r = read_poses(folder, "robot")
    c = read_poses(folder, "camera")
    _close(r.T_base_tcp, T)
    _close(c.T_cam_board, C)
    assert r.names[0] == "pose_000" and c.names[-1] == f"boardpose_{len(T) - 1:03d}"
    assert "folder" in r.form.format and c.form.rotation_source == "format"


def test_headerless_rows_and_ur_literals(tmp_path):
    T = _truth(seed=10)
    ur = se3.ur_pose_from_T(T)
    s = read_poses(_write(tmp_path, "six.txt", "\n".join(" ".join(f"{v:.17g}" for v in r)
                                                          for r in ur)))
    _close(s.T_base_tcp, T)
    assert s.form.rotation_source == "assumed"
    s = read_poses(_write(tmp_path, "lit.txt", "\n".join(se3.ur_pose_string_from_T(M, 12)
                                                          for M in T)))
    _close(s.T_base_tcp, T, 1e-8)


def test_rotation_drift_repaired_with_a_note(tmp_path):
    T = _truth(seed=11)
    Tb = T.copy()
    Tb[:, :3, :3] *= 1.001            # 0.1 % scale drift: repairable
    s = read_poses(_write(tmp_path, "d.json", json.dumps(Tb.tolist())))
    _close(s.T_base_tcp, T, 1e-6)
    assert any("re-orthonormalised" in n for n in s.form.notes)


def test_guess_units():
    assert guess_units(np.array([[0.4, 0.1, 0.3]]))[0] == "m"
    assert guess_units(np.array([[400.0, 100.0, 300.0]]))[0] == "mm"
    assert guess_units(np.array([[8.0, 0, 0]]))[2] == "weak"


# ------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("name, text, expect", [
    ("a.csv", "x,y,z,rx,ry,rz\n0,0,0,0,0,0\n0,abc,0,0,0,0\n", ["a.csv", "line 3", "field 'y'",
                                                                "expected a number"]),
    ("b.csv", "x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,2\n", ["line 2", "unit quaternion"]),
    ("c.csv", "t,x,y,z,rx,ry,rz\n2,0,0,0,0,0,0\n1,0,0,0,0,0,0\n", ["line 3", "field 't'",
                                                                  "increasing timestamps"]),
    ("d.csv", "x,y,z,rx,ry,rz\n0,0,nan,0,0,0\n", ["line 2", "field 'z'", "finite"]),
    ("e.csv", "a,b,c\n1,2,3\n", ["expected position columns"]),
    ("f.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2\n", ["line 4", "0 0 0 1"]),
    ("g.txt", "1 0 0 0\n0 3 0 0\n0 0 1 0\n0 0 0 1\n", ["line 1", "rotation matrix"]),
    ("h.txt", "3\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ["announces 3 matrices"]),
    ("i.json", "[[1, 2], [3]]", ["i.json", "expected"]),
    ("j.txt", "", ["empty file"]),
    ("k.txt", "1 2 3\n4 5 6\n", ["got 3 numbers"]),
])
def test_malformed_inputs_name_file_line_field(tmp_path, name, text, expect):
    p = _write(tmp_path, name, text)
    with pytest.raises(InputError) as e:
        read_poses(p)
    msg = str(e.value)
    for piece in expect:
        assert piece in msg, msg
    assert "\n" not in msg


def test_bad_options_and_missing_file(tmp_path):
    p = _write(tmp_path, "a.csv", "x,y,z,rx,ry,rz\n0,0,0,0,0,0\n")
    for kw in ({"units": "cm"}, {"rotation": "euler-xyz"}, {"rotation": "euler-xYz-deg"},
               {"rotation": "quat-xyzw"}, {"time_column": "host_time"}):
        with pytest.raises(InputError):
            read_poses(p, **kw)
    with pytest.raises(InputError, match="expected an existing"):
        read_poses(tmp_path / "missing.csv")


def test_pose_series_invariants():
    with pytest.raises(InputError):
        RobotPoses(T_base_tcp=np.zeros((2, 3, 3)), source="x", form=PoseForm.fixed("x", "robot"))
    with pytest.raises(InputError):
        RobotPoses(T_base_tcp=np.tile(np.eye(4), (2, 1, 1)), t_s=np.zeros(3), source="x",
                   form=PoseForm.fixed("x", "robot"))


def test_pose_form_records_keep_the_result_file_keys(tmp_path):
    """`as_dict()` is what the result file and the stage products carry: a form the format fixes
    (PnP board poses, a bag) has the 15 keys it always had, a read file the full record."""
    fixed = PoseForm.fixed("board poses (PnP)", "camera", names=True).as_dict()
    assert fixed == {"format": "board poses (PnP)", "kind": "camera", "holds": "T_cam_board",
                     "units": "m", "units_source": "format", "units_guess_strength": "clear",
                     "units_candidates": ["m"], "rotation": "matrix", "rotation_source": "format",
                     "rotation_candidates": ["matrix"], "rotation_alternatives": [],
                     "inverted": False, "inverted_source": "format", "names": True, "notes": []}
    assert list(fixed) == ["format", "kind", "holds", "units", "units_source",
                           "units_guess_strength", "units_candidates", "rotation",
                           "rotation_source", "rotation_candidates", "rotation_alternatives",
                           "inverted", "inverted_source", "names", "notes"]
    T = _truth()
    lines = ["x,y,z,rx,ry,rz"] + [",".join(f"{v:.17g}" for v in [*T[i, :3, 3], *r])
                                  for i, r in enumerate(se3.rotvec_from_T(T))]
    form = read_poses(_write(tmp_path, "r.csv", "\n".join(lines))).form.as_dict()
    assert list(form) == ["format", "kind", "holds", "count", "units", "units_source",
                          "units_guess", "units_guess_strength", "median_translation_file_units",
                          "units_candidates", "rotation", "rotation_source", "rotation_fields",
                          "rotation_candidates", "rotation_alternatives", "inverted",
                          "inverted_source", "time_field", "times", "repeated_timestamps", "names",
                          "max_rotation_drift", "notes", "columns"]
    assert form["time_field"] is None and form["columns"] == ["x", "y", "z", "rx", "ry", "rz"]


# ------------------------------------------------------------------------------- fuzzing

_SUFFIXES = [".csv", ".txt", ".json", ".yaml", ".npz", ""]


def _only_input_errors(data: bytes, suffix: str, kind: str = "robot"):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"f{suffix}"
        p.write_bytes(data)
        try:
            s = read_poses(p, kind)
        except InputError as exc:
            assert str(exc)
            return
        assert np.all(np.isfinite(getattr(s, s.name))) and len(s) >= 1


# HANDEYE_FUZZ_EXAMPLES raises the count for a long local run; CI keeps the fast default.
_fuzz = settings(max_examples=int(os.environ.get("HANDEYE_FUZZ_EXAMPLES", "150")), deadline=None, suppress_health_check=list(HealthCheck))


@_fuzz
@given(st.binary(max_size=300), st.sampled_from(_SUFFIXES))
def test_fuzz_random_bytes(data, suffix):
    _only_input_errors(data, suffix)


_tok = st.one_of(st.sampled_from(["x", "y", "z", "rx", "ry", "rz", "qx", "qy", "qz", "qw", "t",
                                  "timestamp", "image", "m00", "roll", "nan", "inf", "-", "1e999",
                                  "p[", "]", "#", "", " ", "\"", "actual_TCP_pose_0", "4", "88"]),
                 st.floats(allow_nan=True, allow_infinity=True).map(repr),
                 st.integers(-10 ** 6, 10 ** 6).map(str), st.text(max_size=4))
_line = st.lists(_tok, max_size=9).flatmap(
    lambda toks: st.sampled_from([",", ";", "\t", " "]).map(lambda d: d.join(toks)))


@_fuzz
@given(st.lists(_line, max_size=8), st.sampled_from(_SUFFIXES[:2] + [""]))
def test_fuzz_malformed_csv_and_text(lines, suffix):
    _only_input_errors("\n".join(lines).encode("utf-8", "surrogatepass"), suffix)


@_fuzz
@given(st.sampled_from(["x,y,z,rx,ry,rz", "timestamp,x,y,z,qx,qy,qz,qw", "image,x,y,z,rx,ry,rz",
                        "x,y,z,roll,pitch,yaw", ",".join(f"m{i}{j}" for i in range(4)
                                                         for j in range(4))]),
       st.lists(st.lists(st.one_of(st.floats(-1e4, 1e4), st.just(float("nan")),
                                   st.sampled_from(["", "a", "1,2"])), min_size=0, max_size=17),
                min_size=1, max_size=5))
def test_fuzz_headers_with_wrong_rows(header, rows):
    text = header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows)
    _only_input_errors(text.encode(), ".csv")


_json = st.recursive(st.one_of(st.none(), st.booleans(), st.floats(), st.integers(-5, 5),
                               st.text(max_size=3)),
                     lambda ch: st.one_of(st.lists(ch, max_size=5),
                                          st.dictionaries(st.sampled_from(
                                              ["x", "y", "z", "rx", "ry", "rz", "T", "poses",
                                               "image", "t", "robot", "camera", "qw"]), ch,
                                              max_size=6)), max_leaves=40)


@_fuzz
@given(_json, st.sampled_from([".json", ".yaml"]), st.sampled_from(["robot", "camera"]))
def test_fuzz_structured_documents(doc, suffix, kind):
    text = json.dumps(doc) if suffix == ".json" else yaml.safe_dump(doc)
    _only_input_errors(text.encode(), suffix, kind)


@_fuzz
@given(st.lists(st.lists(st.floats(-2, 2), min_size=4, max_size=4), min_size=4, max_size=4),
       st.sampled_from([".json", ".txt"]))
def test_fuzz_near_matrices(rows, suffix):
    M = np.array(rows)
    text = json.dumps([M.tolist()]) if suffix == ".json" else "\n".join(
        " ".join(repr(v) for v in r) for r in rows)
    _only_input_errors(text.encode(), suffix)


def test_fuzz_npz_variants(tmp_path):
    rng = np.random.default_rng(0)
    cases = [dict(rvec=np.zeros(2), tvec=np.zeros(3)), dict(rvec=np.array(["a", "b", "c"]),
                                                            tvec=np.zeros(3)),
             dict(T=np.full((4, 4), np.nan)), dict(other=np.zeros(3)),
             dict(rvec=rng.normal(size=(3, 3)), tvec=rng.normal(size=(2, 3))),
             dict(T=rng.normal(size=(2, 4, 4)))]
    for k, c in enumerate(cases):
        p = tmp_path / f"c{k}.npz"
        np.savez(p, **c)
        with pytest.raises(InputError):
            read_poses(p, "camera")


# ------------------------------------------------------------------------------- datasets

def test_moveit_pose_samples():
    p = need_dataset("moveit-calibration", "pose_samples.json")
    r, c = read_poses(p, "robot"), read_poses(p, "camera")
    assert len(r) == len(c) == 50
    assert r.T_base_tcp[0, 0, 3] == pytest.approx(0.263275187959874)
    assert c.T_cam_board[0, 2, 3] == pytest.approx(0.9215995861113058)
    assert r.form.units == "m" and c.form.units == "m"


def test_doosan_folder_mm_robot_m_board():
    folder = need_dataset("doosan-charuco", "data", "poses")
    r, c = read_poses(folder, "robot"), read_poses(folder, "camera")
    assert len(r) == len(c) == 31
    assert r.form.units == "mm" and c.form.units == "m"
    # pose_000.txt: translation (447.000044, -0.000004, 395.499861) mm
    assert np.allclose(r.T_base_tcp[0, :3, 3], [0.447000044, -4e-9, 0.395499861])
    assert c.T_cam_board[0, 2, 3] == pytest.approx(0.41052578, abs=1e-8)
    assert "31 robot poses" in describe(r)


def test_tabb_robot_cali():
    p = need_dataset("tabb-usda-ds1", "datasets", "1", "robot_cali.txt")
    s = read_poses(p, "robot", inverted=True)
    assert len(s) == 88 and s.form.format == "tabb-count-4x4" and s.form.units == "mm"
    F = se3.inv(s.T_base_tcp[0])
    assert np.allclose(F[:3, 3], [-0.525397105, 0.907647285, -0.011588263])


def test_vendor_angle_and_numbered_quaternion_columns(tmp_path):
    T = _truth(seed=12)
    abc = Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX", degrees=True)      # KUKA A,B,C
    lines = ["x,y,z,a,b,c"] + [",".join(f"{v:.17g}" for v in [*(1000 * T[i, :3, 3]), *abc[i]])
                               for i in range(len(T))]
    s = read_poses(_write(tmp_path, "kuka.csv", "\n".join(lines)))
    _close(s.T_base_tcp, T)
    assert s.form.rotation == "euler-ZYX-deg" and s.form.rotation_source == "assumed"
    assert len(s.form.rotation_candidates) > 1
    wpr = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz", degrees=True)      # FANUC W,P,R
    lines = ["x,y,z,w,p,r"] + [",".join(f"{v:.17g}" for v in [*(1000 * T[i, :3, 3]), *wpr[i]])
                               for i in range(len(T))]
    _close(read_poses(_write(tmp_path, "fanuc.csv", "\n".join(lines))).T_base_tcp, T)
    q = se3.quat_wxyz_from_T(T)                                                 # ABB q1..q4
    lines = ["x,y,z,q1,q2,q3,q4"] + [",".join(f"{v:.17g}" for v in [*(1000 * T[i, :3, 3]), *q[i]])
                                     for i in range(len(T))]
    s = read_poses(_write(tmp_path, "abb.csv", "\n".join(lines)))
    _close(s.T_base_tcp, T)
    assert list(s.form.rotation_candidates) == ["quat-wxyz", "quat-xyzw"]
