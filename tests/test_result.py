"""Result file: fixed keys, consistency of the transform forms, round trip, atomic writes."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace
import os

import numpy as np
import pytest
import yaml

from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.solve.motions import HandEyeSolution
from pipeline.output.result import (FIXED_KEYS, TRANSFORM_KEYS, check_consistency, load_result,
                             read_result, write_result)


def solution_of(setup="eye-in-hand", seed=3):
    rng = np.random.default_rng(seed)
    X = se3.T_from_rotvec(rng.normal(0, 0.1, 3), rng.normal(0, 1.0, 3))
    other = X @ se3.T_from_rotvec([1e-3, 0, 0], [0, 1e-3, 0])
    name = "T_tcp_cam" if setup == "eye-in-hand" else "T_base_cam"
    return HandEyeSolution(
        setup=setup, name=name, X=X, method="new-mean",
        answers={"new-mean": X, "tsai": other, "broken": None},
        distances={"new-mean": {"rotation_deg": 0.0, "translation_mm": 0.0},
                   "tsai": {"rotation_deg": float(se3.rotation_error_deg(X, other)),
                            "translation_mm": float(se3.translation_error_mm(X, other))},
                   "broken": {"error": "degenerate"}},
        pairs=np.array([[0, 1], [0, 2], [1, 2]]),
        residual_rot_deg=np.array([0.01, 0.02, 0.03]), residual_trans_mm=np.array([0.1, 0.2, 0.3]),
        T_world_board=se3.T_from_rotvec([0.5, 0, 0.1], [0, 0, 1.0]),
        board_rot_deg=np.array([0.01, 0.02, 0.01]), board_trans_mm=np.array([0.3, 0.2, 0.1]),
        observability={"min_angle_deg": 20.0, "condition": np.float64(2.5)},
        diagnostics={"iterations": np.int64(4)})


def test_fixed_keys_and_forms_agree(tmp_path):
    sol = solution_of()
    p = write_result(tmp_path / "handeye.yaml", sol,
                     uncertainty={"rotation_deg": 0.05, "translation_mm": 0.4, "method": "bootstrap",
                                  "count": 200, "seed": 0},
                     time_offset_s=None, inputs={"robot.csv": "ab" * 32})
    data = yaml.safe_load(p.read_text())
    assert list(data)[:len(FIXED_KEYS)] == list(FIXED_KEYS)
    assert data["schema"] == 1 and data["setup"] == "eye-in-hand" and data["name"] == "T_tcp_cam"
    assert set(TRANSFORM_KEYS) <= set(data["transform"])
    assert data["uncertainty"]["method"] == "bootstrap" and data["uncertainty"]["count"] == 200
    assert data["time_offset_s"] is None
    tr = data["transform"]
    X = np.asarray(tr["matrix"])
    np.testing.assert_allclose(X, sol.X, atol=1e-15)
    np.testing.assert_allclose(tr["translation_m"], sol.X[:3, 3], atol=1e-15)
    R_q = se3.T_from_quat_xyzw([0, 0, 0], tr["quat_xyzw"])[:3, :3]
    R_v = se3.so3_exp(np.asarray(tr["rotvec_rad"]))
    assert np.degrees(se3.rotation_angle_rad(R_q.T @ X[:3, :3])) < 1e-6
    assert np.degrees(se3.rotation_angle_rad(R_v.T @ X[:3, :3])) < 1e-6
    T_ur = se3.T_from_ur_pose_string(tr["ur_pose"])
    assert tr["ur_pose"].startswith("p[")
    assert se3.translation_error_mm(sol.X, T_ur) < 1e-5 and se3.rotation_error_deg(sol.X, T_ur) < 1e-6
    np.testing.assert_allclose(np.asarray(data["inverse"]["matrix"]) @ X, np.eye(4), atol=1e-12)
    assert data["inverse"]["name"] == "T_cam_tcp"
    assert "camera" in data["meaning"] and "TCP" in data["meaning"]
    assert data["solvers"]["tsai"]["rotation_deg_from_chosen"] == pytest.approx(
        float(se3.rotation_error_deg(sol.X, sol.answers["tsai"])))
    assert data["solvers"]["broken"]["matrix"] is None
    assert data["residuals"]["axxb_translation_mm"]["max"] == pytest.approx(0.3)
    assert data["residuals"]["board_constancy"]["name"] == "T_base_board"
    assert "numpy" in data["software"] and "handeye" in data["software"]
    check_consistency(data)


def test_round_trip_bit_exact(tmp_path):
    sol = solution_of("eye-to-hand", seed=9)
    rd = {"samples": [{"image": "a.png", "T_base_tcp": np.eye(4)}], "note": "x"}
    p = write_result(tmp_path / "r.yaml", sol, time_offset_s=0.0123,
                     uncertainty={"rotation_deg": 0.1, "translation_mm": 1.0, "method": "bootstrap"},
                     samples={"used": ["a.png"], "dropped": [{"image": "b.png", "reason": "blurred"}]},
                     report_data=rd, verdict={"level": "good", "reasons": []})
    res = load_result(p)
    assert res.setup == "eye-to-hand" and res.name == "T_base_cam"
    assert np.array_equal(res.X, sol.X)
    np.testing.assert_allclose(res.X_inv, se3.inv(sol.X), atol=1e-15)
    assert res.time_offset_s == 0.0123
    assert np.array_equal(res.answers["tsai"], sol.answers["tsai"])
    assert res.answers["broken"] is None
    assert res.distances["tsai"]["rotation_deg"] == pytest.approx(sol.distances["tsai"]["rotation_deg"])
    assert res.samples["dropped"][0]["reason"] == "blurred"
    assert res.samples["count_used"] == 1 and res.samples["count_dropped"] == 1
    assert res.report_data["samples"][0]["T_base_tcp"] == np.eye(4).tolist()
    assert res.verdict["level"] == "good"
    assert res.residuals["board_constancy"]["name"] == "T_tcp_board"
    # Writing what was read gives the same fixed keys again.
    p2 = write_result(tmp_path / "r2.yaml", sol, time_offset_s=0.0123)
    a, b = read_result(p), read_result(p2)
    assert a["transform"] == b["transform"]


def test_inconsistent_forms_are_caught(tmp_path):
    p = write_result(tmp_path / "r.yaml", solution_of())
    data = read_result(p)
    data["transform"]["rotvec_rad"][0] += 0.01
    with pytest.raises(InputError, match="rotvec_rad"):
        check_consistency(data)
    data = read_result(p)
    data["transform"]["ur_pose"] = "p[0, 0, 0, 0, 0, 0]"
    with pytest.raises(InputError, match="ur_pose"):
        check_consistency(data)


def test_atomic_write_leaves_old_file_on_error(tmp_path):
    p = write_result(tmp_path / "handeye.yaml", solution_of())
    before = p.read_bytes()

    class Boom:
        def tolist(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_result(p, solution_of(seed=5), report_data={"x": Boom()})
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["handeye.yaml"]
    # No file at all when the first write fails.
    q = tmp_path / "new.yaml"
    with pytest.raises(RuntimeError):
        write_result(q, solution_of(), report_data={"x": Boom()})
    assert not q.exists() and sorted(os.listdir(tmp_path)) == ["handeye.yaml"]


def test_atomic_write_failure_during_write_removes_temp(tmp_path, monkeypatch):
    p = write_result(tmp_path / "handeye.yaml", solution_of())
    before = p.read_bytes()

    def bad_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", bad_replace)
    with pytest.raises(OSError):
        write_result(p, solution_of(seed=7))
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["handeye.yaml"]


def test_read_rejects_bad_files(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("schema: 1\nsetup: eye-in-hand\n")
    with pytest.raises(InputError, match="name"):
        read_result(p)
    p.write_text("a: [\n")
    with pytest.raises(InputError, match="YAML"):
        read_result(p)
    with pytest.raises(InputError):
        read_result(tmp_path / "missing.yaml")
    ok = write_result(tmp_path / "ok.yaml", solution_of())
    data = yaml.safe_load(ok.read_text())
    data["schema"] = 2
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="schema"):
        read_result(p)


def test_wrong_setup_name_rejected(tmp_path):
    # HandEyeSolution refuses this itself; the writer also takes plain records (a solution read
    # back from solution.yaml), so it checks again.
    good = solution_of()
    sol = SimpleNamespace(**{f.name: getattr(good, f.name) for f in dataclasses.fields(good)})
    sol.name = "T_base_cam"
    with pytest.raises(InputError):
        write_result(tmp_path / "r.yaml", sol)
    assert not (tmp_path / "r.yaml").exists()


def test_pinned_blocks_sit_after_the_verdict_and_the_refinements_are_named_apart(tmp_path):
    """`integration` (and `advice`) follow the verdict as product.md pins them; the reprojection
    refinement is `reprojection_refinement`, never a second `refinement` beside `solvers.refined`;
    the report's bulk data is a reference to the file beside the result."""
    sol = solution_of(seed=4)
    integ = {"ros2_static_transform": "ros2 run tf2_ros static_transform_publisher --x 0 ...",
             "urscript": "set_tcp(p[0, 0, 0, 0, 0, 0])"}
    p = write_result(tmp_path / "handeye.yaml", sol, verdict={"level": "good", "reasons": []},
                     integration=integ, advice={"steps": []},
                     refinement={"what": "reprojection", "matrix": sol.X},
                     report_data={"images": [{"image": "a.png"}]})
    doc = read_result(p)
    keys = list(doc)
    assert keys.index("verdict") < keys.index("advice") < keys.index("integration") < keys.index("solvers")
    assert doc["integration"] == integ
    assert "refinement" not in doc and doc["reprojection_refinement"]["what"] == "reprojection"
    assert doc["report_data"]["file"] == "handeye.report_data.json"
    assert load_result(p).report_data == {"images": [{"image": "a.png"}]}
    assert (tmp_path / "handeye.report_data.json").is_file()
