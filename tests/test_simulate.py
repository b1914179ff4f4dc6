"""Simulator: determinism, the exact hand-eye chain in memory and in the written files, pose
diversity, noise levels, rendered sets that the detector reads, and the CLI."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.core import se3
from pipeline.images.camera import CameraModel, read_camera
from pipeline.core.setup import Setup
from pipeline.sim.simulate import default_camera, simulate_dataset, simulate_poses

SMALL_CAMERA = CameraModel.from_params(400.0, 399.0, 241.2, 148.7, [-0.1, 0.07, 0.0004, -0.0003, 0.0],
                                       480, 300)


def _digest(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _read_pose_csv(path: Path):
    lines = path.read_text().splitlines()
    assert lines[0] == "image,x,y,z,rx,ry,rz"
    names = [ln.split(",")[0] for ln in lines[1:]]
    vals = np.array([[float(v) for v in ln.split(",")[1:]] for ln in lines[1:]])
    return names, se3.T_from_ur_pose(vals)


@pytest.mark.parametrize("setup", list(Setup))
def test_chain_exact_in_memory_and_in_files(tmp_path, setup):
    ds = simulate_dataset(tmp_path, seed=3, setup=setup, n=15, render=False)
    t = ds.truth
    rot, trans = t.chain_residual()
    assert rot < 1e-9 and trans < 1e-9
    # The files say the same, to their printed precision (1e-10 m, 1e-10 rad).
    names_r, T_base_tcp = _read_pose_csv(tmp_path / "robot.csv")
    names_c, T_cam_board = _read_pose_csv(tmp_path / "camera_poses.csv")
    assert names_r == names_c == list(t.names)
    gt = yaml.safe_load((tmp_path / "ground_truth.yaml").read_text())
    X = np.array(gt["matrix"])
    assert gt["setup"] == setup and gt["name"] == ("T_tcp_cam" if setup == "eye-in-hand" else "T_base_cam")
    fixed_name = "T_base_board" if setup == "eye-in-hand" else "T_tcp_board"
    fixed = np.array(gt[fixed_name])
    T_robot = T_base_tcp if setup == "eye-in-hand" else se3.inv(T_base_tcp)
    chain = T_robot @ X @ T_cam_board
    assert np.max(se3.translation_error_mm(fixed, chain)) < 1e-5
    assert np.max(se3.rotation_error_deg(fixed, chain)) < 1e-6
    # AX = XB on every motion pair, the solver-facing form of the same identity.
    A = se3.inv(T_robot[1:]) @ T_robot[:-1]
    B = T_cam_board[1:] @ se3.inv(T_cam_board[:-1])
    assert np.abs(A @ X - X @ B).max() < 1e-7
    assert gt["camera"]["fx"] == ds.camera.fx and gt["seed"] == 3
    assert read_camera(tmp_path / "camera.yaml").fx == ds.camera.fx
    assert not (tmp_path / "images").exists() and not (tmp_path / "config.yaml").exists()


def test_deterministic_with_seed(tmp_path):
    a = simulate_dataset(tmp_path / "a", seed=5, n=10, render=False, robot_noise=(0.1, 0.5),
                         camera_noise=(0.05, 0.2))
    b = simulate_dataset(tmp_path / "b", seed=5, n=10, render=False, robot_noise=(0.1, 0.5),
                         camera_noise=(0.05, 0.2))
    c = simulate_dataset(tmp_path / "c", seed=6, n=10, render=False, robot_noise=(0.1, 0.5),
                         camera_noise=(0.05, 0.2))
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a")["robot.csv"] != _digest(tmp_path / "c")["robot.csv"]
    assert np.array_equal(a.truth.X, b.truth.X) and not np.allclose(a.truth.X, c.truth.X)
    # Noise draws do not move the true poses of a seed.
    assert np.array_equal(simulate_dataset(tmp_path / "d", seed=5, n=10, render=False).truth.T_cam_board,
                          a.truth.T_cam_board)


def test_pose_noise_levels(tmp_path):
    ds = simulate_dataset(tmp_path, seed=1, n=40, render=False, robot_noise=(0.2, 1.0),
                          camera_noise=(0.1, 0.5))
    t = ds.truth
    def spread(T_true, T_noisy):
        d = se3.inv(T_true) @ T_noisy  # the right-multiplied perturbation
        rot = np.rad2deg(se3.so3_log(d[:, :3, :3])).std()
        trans = (d[:, :3, 3] * 1e3).std()
        return rot, trans
    r_rot, r_tr = spread(t.T_base_tcp, ds.T_base_tcp_written)
    c_rot, c_tr = spread(t.T_cam_board, ds.T_cam_board_written)
    assert 0.15 < r_rot < 0.25 and 0.8 < r_tr < 1.2
    assert 0.07 < c_rot < 0.13 and 0.4 < c_tr < 0.6
    gt = yaml.safe_load((tmp_path / "ground_truth.yaml").read_text())
    assert gt["noise"]["robot_trans_mm"] == 1.0


@pytest.mark.parametrize("setup", list(Setup))
def test_views_diverse_and_board_in_image(setup):
    from pipeline.images.board import load_board
    from pipeline.sim.simulate import DEFAULT_BOARD
    cam = default_camera()
    t = simulate_poses(seed=2, setup=setup, n=20, camera=cam)
    T = t.T_base_tcp
    # Robot rotations relative to the first pose: 20-90 degrees for most, about several axes.
    rel = se3.inv(T[:1]) @ T[1:]
    ang = np.rad2deg(se3.rotation_angle_rad(rel[:, :3, :3]))
    assert np.median(ang) > 20 and ang.max() < 120
    w = se3.so3_log(rel[:, :3, :3])
    axes = w / np.linalg.norm(w, axis=1, keepdims=True)
    sv = np.linalg.svd(axes, compute_uv=False)
    assert sv[2] / sv[0] > 0.2  # rotation axes span 3D
    # Every board corner projects inside the image, in front of the camera.
    _, obj = load_board(DEFAULT_BOARD).object_points()
    for Tc in t.T_cam_board:
        pc = obj @ Tc[:3, :3].T + Tc[:3, 3]
        assert pc[:, 2].min() > 0.1
        uv = cam.project(pc)
        assert uv.min() > 0 and uv[:, 0].max() < cam.width - 1 and uv[:, 1].max() < cam.height - 1
    # Tilts off the board normal: 10-40 deg (plus the small off-centre pan/tilt).
    tilt = np.rad2deg(np.arccos(np.clip(t.T_cam_board[:, 2, 2], -1, 1)))
    assert tilt.min() > 2 and tilt.max() < 60 and np.median(tilt) > 15


def test_rendered_set_detects_and_is_deterministic(tmp_path):
    from pipeline.images.board import load_board
    from pipeline.images.detect_folder import detect_folder
    from pipeline.images.board_pose import estimate_board_poses
    a = simulate_dataset(tmp_path / "a", seed=4, n=4, render=True, camera=SMALL_CAMERA, supersample=2)
    simulate_dataset(tmp_path / "b", seed=4, n=4, render=True, camera=SMALL_CAMERA, supersample=2)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    images = sorted(p.name for p in (tmp_path / "a" / "images").iterdir())
    assert images == list(a.truth.names)
    cfg = yaml.safe_load((tmp_path / "a" / "config.yaml").read_text())
    assert cfg["pair_by"] == "name" and cfg["images"] == "images/" and cfg["board"] == "board.yaml"
    assert cfg["robot_poses"] == {"path": "robot.csv", "units": "m", "rotation": "rotvec",
                                  "inverted": False, "time_column": None}
    assert cfg["ground_truth"] == "ground_truth.yaml" and cfg["camera"] == "camera.yaml"
    spec = load_board(tmp_path / "a" / "board.yaml")
    dets = detect_folder(tmp_path / "a" / "images", spec, workers=1, cache_dir=False)
    assert all(d.ok for d in dets) and all(d.count >= 0.8 * spec.max_points for d in dets)
    poses = estimate_board_poses(dets, read_camera(tmp_path / "a" / "camera.yaml"))
    names = list(a.truth.names)
    for p in poses:
        T_true = a.truth.T_cam_board[names.index(p.image)]
        assert p.ok and se3.translation_error_mm(T_true, p.T_cam_board) < 2.0


def test_simulate_cli(tmp_path):
    from cli.main import main
    assert main(["simulate", "-o", str(tmp_path / "s"), "--seed", "1", "--n", "6",
                 "--setup", "eye-to-hand"]) == 0
    gt = yaml.safe_load((tmp_path / "s" / "ground_truth.yaml").read_text())
    assert gt["setup"] == "eye-to-hand" and "T_tcp_board" in gt and gt["n"] == 6
    import cv2
    assert main(["simulate", "-o", str(tmp_path / "j"), "--n", "3", "--render", "--format", "jpg",
                 "--size", "320x200"]) == 0
    imgs = sorted((tmp_path / "j" / "images").iterdir())
    assert [p.name for p in imgs] == ["img_000.jpg", "img_001.jpg", "img_002.jpg"]
    assert cv2.imread(str(imgs[0]), cv2.IMREAD_GRAYSCALE).shape == (200, 320)
    assert read_camera(tmp_path / "j" / "camera.yaml").image_size == (320, 200)
    assert main(["simulate", "-o", str(tmp_path / "t"), "--setup", "eye-on-hand"]) == 2
    assert main(["simulate", "-o", str(tmp_path / "t"), "--size", "960by600"]) == 2
    assert main(["simulate", "-o", str(tmp_path / "t"), "--n", "1"]) == 2
