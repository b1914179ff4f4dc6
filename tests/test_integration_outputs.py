"""The ready-to-use outputs (pipeline.output.integration): every form parses back to X within 1e-9,
with the frames named as configured, for both setups; the pinned lines sit in the result file."""

from __future__ import annotations

import ast

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.output import integration as ig

TOL = 1e-9


def _close(T, X):
    assert np.max(np.abs(np.asarray(T) - np.asarray(X))) < TOL


def _X(seed):
    rng = np.random.default_rng(seed)
    return se3.make_T(se3.so3_exp(rng.normal(size=3) * 1.5), rng.normal(size=3) * 0.4)


FRAMES = ig.Frames(base="base", tool="flange", camera="cam_optical")


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
@given(seed=st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_every_form_round_trips(setup, seed):
    X = _X(seed)
    parent = "flange" if setup == "eye-in-hand" else "base"
    T, p, c = ig.parse_ros2_command(ig.ros2_static_transform(X, setup, FRAMES))
    _close(T, X)
    assert (p, c) == (parent, "cam_optical")
    launch = ig.ros2_launch(X, setup, FRAMES, "cell-1")
    ast.parse(launch)                                   # a valid Python launch file
    T, p, c = ig.parse_ros2_launch(launch)
    _close(T, X)
    assert (p, c) == (parent, "cam_optical")
    T, p, c = ig.parse_moveit_launch(ig.moveit_launch(X, setup, FRAMES))
    _close(T, X)
    assert (p, c) == (parent, "cam_optical")
    T, d = ig.parse_easy_handeye(ig.easy_handeye_yaml(X, setup, FRAMES))
    _close(T, X)
    assert d["eye_on_hand"] is (setup == "eye-in-hand") and d["tracking_base_frame"] == "cam_optical"
    assert d["robot_base_frame"] == "base"
    _close(ig.parse_urscript(ig.urscript_line(X, setup)), X)
    _close(ig.parse_urscript(ig.urscript(X, setup, FRAMES)), X)


def test_urscript_forms_per_setup():
    X = _X(1)
    assert ig.urscript_line(X, "eye-in-hand").startswith("set_tcp(p[")
    e2h = ig.urscript(X, "eye-to-hand", FRAMES)
    assert "pose_trans(T_base_cam, p_cam)" in e2h and ig.urscript_line(X, "eye-to-hand") in e2h


def test_moveit_rpy_comment_is_the_same_rotation():
    import re

    from scipy.spatial.transform import Rotation

    X = _X(2)
    text = ig.moveit_launch(X, "eye-in-hand", ig.Frames())
    rpy = [float(v) for v in re.search(r'rpy="([^"]+)"', text).group(1).split()]
    R = Rotation.from_euler("xyz", rpy).as_matrix()
    assert np.max(np.abs(R - X[:3, :3])) < TOL


def test_default_frames_and_bad_names():
    f = ig.Frames()
    assert (f.base, f.tool, f.camera) == ("base_link", "tool0", "camera_color_optical_frame")
    assert f.parent_child("eye-in-hand") == ("tool0", "camera_color_optical_frame")
    assert f.parent_child("eye-to-hand") == ("base_link", "camera_color_optical_frame")
    with pytest.raises(InputError, match="frames.camera"):
        ig.Frames(camera="cam frame; rm -rf")


def test_files_beside_the_result_and_pinned_block(tmp_path):
    X = _X(3)
    paths = ig.write_integration(X, "eye-in-hand", ig.Frames(), "demo", tmp_path / "handeye.yaml")
    names = sorted(p.name for p in paths)
    assert names == sorted(f"handeye.{v}" for v in ig.FILES.values())
    block = ig.integration_block(X, "eye-in-hand", ig.Frames(), tmp_path / "handeye.yaml")
    cmd = block["ros2_static_transform"]
    assert cmd.startswith("ros2 run tf2_ros static_transform_publisher --x ")
    assert cmd.endswith("--frame-id tool0 --child-frame-id camera_color_optical_frame")
    assert (tmp_path / "handeye.ros2_static_transform.sh").read_text().strip() == cmd
    _close(ig.parse_urscript(block["urscript"]), X)


def test_solve_writes_the_outputs_and_pins_them(tmp_path):
    """`handeye solve` with --frame-* options: the result's integration block and the files."""
    from cli.main import main
    from fixtures.scenes import make_scene
    from pipeline.output.result import read_result

    s = make_scene(n=10, seed=4, setup="eye-to-hand", camera_noise_deg=0.01, camera_noise_mm=0.1)
    rows = ["x,y,z,rx,ry,rz"]
    cam = ["x,y,z,rx,ry,rz"]
    for P, C in zip(s.T_base_tcp, s.T_cam_board):
        rows.append(",".join(f"{v:.12f}" for v in se3.ur_pose_from_T(P)))
        cam.append(",".join(f"{v:.12f}" for v in se3.ur_pose_from_T(C)))
    (tmp_path / "robot.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "cam.csv").write_text("\n".join(cam) + "\n")
    out = tmp_path / "res" / "cell.yaml"
    assert main(["solve", "--robot-poses", str(tmp_path / "robot.csv"), "--camera-poses",
                 str(tmp_path / "cam.csv"), "--units", "m", "--camera-units", "m",
                 "--setup", "eye-to-hand", "--bootstrap", "20", "--frame-base", "world",
                 "--frame-camera", "zivid_optical", "-o", str(out)]) == 0
    doc = read_result(out)
    X = np.asarray(doc["transform"]["matrix"])
    T, p, c = ig.parse_ros2_command(doc["integration"]["ros2_static_transform"])
    _close(T, X)
    assert (p, c) == ("world", "zivid_optical")
    assert doc["integration"]["urscript"].startswith("T_base_cam = p[")
    T, p, c = ig.parse_moveit_launch((out.parent / "cell.moveit.launch").read_text())
    _close(T, X)
    assert (out.parent / "cell.report_data.json").is_file()


def test_a_bags_robot_frames_name_the_outputs_unless_frames_are_given():
    """X solved between the tf frames BASE:TOOL is published under those names by default."""
    from types import SimpleNamespace

    from pipeline.run.outputs import frames_of

    cfg = SimpleNamespace(frames={}, robot_frames="world:flange")
    assert frames_of(cfg).parent_child("eye-in-hand") == ("flange", "camera_color_optical_frame")
    assert frames_of(cfg).parent_child("eye-to-hand")[0] == "world"
    cfg = SimpleNamespace(frames={"tool": "tool0"}, robot_frames="world:flange")
    assert frames_of(cfg).tool == "tool0" and frames_of(cfg).base == "world"
    assert frames_of(SimpleNamespace(frames={}, robot_frames=None)).tool == "tool0"
