"""Board poses: rendered views against their true T_cam_board, the planar ambiguity flag, and the
drop reasons."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.core.reasons import Reason
from pipeline.images.board_pose import (AMBIGUITY_RATIO, BoardPose, estimate_board_pose, estimate_board_poses,
                                 keep_mask)
from pipeline.images.camera import CameraModel

BOARD = {"type": "charuco", "dictionary": "DICT_5X5_100", "squares_x": 8, "squares_y": 6,
         "square_length_m": 0.03, "marker_length_m": 0.022}


@dataclass(frozen=True)
class FakeDetection:
    """Only the fields the pose stage reads (the real Detection has more)."""
    image: str
    ok: bool
    reason: Reason | None
    corners_px: np.ndarray
    object_points_m: np.ndarray
    image_size: tuple = (800, 500)


def _camera():
    return CameraModel.from_params(640.0, 639.0, 402.1, 247.3, [-0.1, 0.08, 0.0005, -0.0004, -0.02],
                                   800, 500)


@pytest.fixture(scope="module")
def rendered():
    """8 rendered views at 0.45-0.55 m, detected by the project's detector."""
    from pipeline.images.board import load_board
    from pipeline.images.detect import detect_image
    from pipeline.sim.simulate import render_views, sample_views

    cam = _camera()
    spec = load_board(BOARD)
    rng = np.random.default_rng(11)
    T = sample_views(rng, 8, spec, cam, distance_m=(0.45, 0.55))
    dets = [detect_image(img, spec, name=f"v{i}.png")
            for i, img in enumerate(render_views(T, spec, cam, rng, supersample=2))]
    return cam, spec, T, dets


def test_rendered_board_poses_within_1mm_at_half_a_metre(rendered):
    cam, _, T, dets = rendered
    poses = estimate_board_poses(dets, cam)
    assert [p.image for p in poses] == [d.image for d in dets]
    assert all(p.ok and p.reason is None for p in poses)
    centre = np.array([0.12, 0.09, 0.0, 1.0])  # of the 8x6 x 30 mm pattern
    dist_m = np.linalg.norm((T @ centre)[:, :3], axis=1)
    assert 0.44 < dist_m.min() and dist_m.max() < 0.56
    t_err = np.array([se3.translation_error_mm(Ti, p.T_cam_board) for Ti, p in zip(T, poses)])
    r_err = np.array([se3.rotation_error_deg(Ti, p.T_cam_board) for Ti, p in zip(T, poses)])
    assert t_err.max() < 1.0
    assert r_err.max() < 0.1
    assert all(p.rms_px < 0.3 for p in poses)
    assert not any(p.ambiguous for p in poses)  # tilted, board filling half the image


def test_noise_free_points_give_the_exact_pose():
    cam = _camera()
    from pipeline.images.board import load_board
    _, obj = load_board(BOARD).object_points()
    T = se3.T_from_rotvec([-0.1, -0.05, 0.5], [0.3, -0.2, 0.1])
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3])
    p = estimate_board_pose(FakeDetection("a", True, None, uv, obj), cam)
    assert p.ok and p.rms_px < 1e-6
    assert se3.translation_error_mm(T, p.T_cam_board) < 1e-6
    assert se3.rotation_error_deg(T, p.T_cam_board) < 1e-6
    assert p.ambiguity_ratio > 100 and not p.ambiguous


def _small_board_points():
    # A 3x3-square ChArUco's 4 inner corners, 2 cm squares: a 4 cm target.
    s = 0.02
    return np.array([[s, s, 0], [2 * s, s, 0], [s, 2 * s, 0], [2 * s, 2 * s, 0]], float)


def test_ambiguity_flag_small_fronto_parallel_board_far_away():
    cam = _camera()
    obj = _small_board_points()
    rng = np.random.default_rng(5)
    flagged = 0
    for k in range(20):
        T = se3.T_from_rotvec([-0.03, -0.03, 1.5], rng.normal(0, np.deg2rad(2.0), 3))
        uv = cam.project(obj @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.3, (4, 2))
        p = estimate_board_pose(FakeDetection(f"far{k}", True, None, uv, obj), cam)
        assert p.ok and p.T_cam_board_alt is not None
        flagged += p.ambiguous
        if p.ambiguous:
            # A real two-fold ambiguity: the other solution is a different orientation.
            assert se3.rotation_error_deg(p.T_cam_board, p.T_cam_board_alt) > 1.0
    assert flagged >= 15
    # The same board close and tilted is not ambiguous.
    T = se3.T_from_rotvec([-0.03, -0.03, 0.25], [0.6, 0.3, 0.0])
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.3, (4, 2))
    p = estimate_board_pose(FakeDetection("near", True, None, uv, obj), cam)
    assert p.ok and not p.ambiguous and p.ambiguity_ratio > AMBIGUITY_RATIO


def test_drop_reasons(rendered):
    cam, _, _, dets = rendered
    d = dets[0]
    failed = FakeDetection("failed.png", False, Reason("no-board", "no board"), np.zeros((0, 2)),
                           np.zeros((0, 3)))
    few = replace(d, image="few.png", corners_px=d.corners_px[:3], object_points_m=d.object_points_m[:3],
                  ids=d.ids[:3], count=3)
    rng = np.random.default_rng(0)
    noisy = replace(d, image="noisy.png", corners_px=d.corners_px + rng.normal(0, 5.0, d.corners_px.shape))
    line = FakeDetection("line.png", True, None, np.array([[10.0, 10], [20, 10], [30, 10], [40, 10]]),
                         np.array([[0.03, 0.03, 0], [0.06, 0.03, 0], [0.09, 0.03, 0], [0.12, 0.03, 0]]))
    poses = estimate_board_poses([failed, few, noisy, line, d], cam, max_rms_px=1.0)
    keep, reasons = keep_mask(poses)
    assert keep.tolist() == [False, False, False, False, True]
    assert reasons["failed.png"] == Reason("no-board", "no board")   # the detector's own reason
    assert {reasons[n].code for n in ("few.png", "noisy.png", "line.png")} == {"board-pose"}
    assert reasons["few.png"].detail.startswith("too few corners: 3")
    assert reasons["noisy.png"].detail.startswith("reprojection RMS") and "> 1 px" in reasons["noisy.png"].detail
    assert reasons["line.png"] == Reason("board-pose", "corners are collinear")
    assert poses[2].rms_px > 1.0 and poses[2].T_cam_board is None


def test_drop_ambiguous_option():
    cam = _camera()
    obj = _small_board_points()
    T = se3.T_from_rotvec([0.0, 0.0, 1.5], [0.0, 0.0, 0.0])
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3]) + np.random.default_rng(1).normal(0, 0.3, (4, 2))
    det = FakeDetection("far", True, None, uv, obj)
    kept = estimate_board_poses([det], cam)[0]
    assert kept.ok and kept.ambiguous
    dropped = estimate_board_poses([det], cam, drop_ambiguous=True)[0]
    assert not dropped.ok and dropped.reason.code == "board-pose"
    assert dropped.reason.detail.startswith("ambiguous planar pose")


def test_board_pose_invariants():
    with pytest.raises(ValueError):
        BoardPose("x", None, 0.1, False, True, None)
    with pytest.raises(ValueError):
        BoardPose("x", None, None, False, False, None)
    with pytest.raises(ValueError, match="must be a Reason"):
        BoardPose("x", None, None, False, False, "no board")
    p = BoardPose("x", np.eye(4), 0.1, False, True, None)
    assert p.T_cam_board.flags.writeable is False


def test_fisheye_camera_pose():
    cam = CameraModel.from_params(400.0, 400.0, 399.5, 249.5, [0.05, -0.01, 0.002, -0.0005], 800, 500,
                                  model="fisheye")
    from pipeline.images.board import load_board
    _, obj = load_board(BOARD).object_points()
    T = se3.T_from_rotvec([-0.1, -0.07, 0.4], [0.2, 0.3, -0.1])
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3])
    p = estimate_board_pose(FakeDetection("fe", True, None, uv, obj), cam)
    assert p.ok and p.rms_px < 1e-4 and se3.translation_error_mm(T, p.T_cam_board) < 1e-3


CHESS = {"type": "chessboard", "squares_x": 9, "squares_y": 7, "square_length_m": 0.03}


def _chess_detection(spec, cam, T, name="c.png"):
    """A noise-free chessboard detection of pose T whose corner k is object point k."""
    ids, obj = spec.object_points()
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3])
    return FakeDetection(name, True, None, uv, obj)


@pytest.mark.parametrize("squares, turns", [((9, 7), [0, 180]), ((8, 8), [0, 90, 180, 270]),
                                            ((10, 7), [0, 180])])
def test_chessboard_candidates_are_the_board_turned_about_its_centre(squares, turns):
    """Every candidate explains the corners equally well and is the pose of the same grid read in
    a turned labelling: candidate k's object points, turned, are the detected ones."""
    from pipeline.images.board import load_board
    from pipeline.images.board_pose import board_symmetries

    spec = load_board({**CHESS, "squares_x": squares[0], "squares_y": squares[1]})
    assert [t for t, _ in board_symmetries(spec)] == turns[1:]
    cam = _camera()
    T = se3.T_from_rotvec([-0.1, -0.08, 0.5], [0.2, -0.1, 0.3])
    p = estimate_board_pose(_chess_detection(spec, cam, T), cam, board=spec)
    assert [c["turn_deg"] for c in p.candidates] == turns
    assert all(not c["second_pnp"] for c in p.candidates)
    np.testing.assert_allclose(p.candidates[0]["T_cam_board"], p.T_cam_board)
    _, obj = spec.object_points()
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3])
    centre = obj.mean(axis=0)
    for c in p.candidates[1:]:
        Tc = c["T_cam_board"]
        # The turned pose maps the grid onto the same set of image points (another labelling).
        uv_c = cam.project(obj @ Tc[:3, :3].T + Tc[:3, 3])
        d = np.linalg.norm(uv_c[:, None] - uv[None], axis=-1).min(axis=1)
        assert d.max() < 1e-6
        # ... and is the board turned by turn_deg about its normal through its centre.
        rel = se3.inv(p.T_cam_board) @ Tc
        assert se3.rotation_angle_rad(rel[:3, :3]) == pytest.approx(np.radians(c["turn_deg"])
                                                                   if c["turn_deg"] <= 180 else
                                                                   np.radians(360 - c["turn_deg"]))
        np.testing.assert_allclose(rel[:3, :3] @ centre + rel[:3, 3], centre, atol=1e-9)


def test_marker_boards_have_no_turn_candidates():
    from pipeline.images.board import load_board
    from pipeline.images.board_pose import board_symmetries

    assert board_symmetries(load_board(BOARD)) == []
    tag = load_board({"type": "aruco", "dictionary": "DICT_APRILTAG_36h11", "marker_length_m": 0.1})
    assert board_symmetries(tag) == []


def test_single_marker_second_pnp_solution_is_a_candidate():
    """A small tag nearly fronto-parallel: IPPE's second solution, refined, is offered."""
    from pipeline.images.board import load_board

    tag = load_board({"type": "aruco", "dictionary": "DICT_APRILTAG_36h11", "marker_length_m": 0.05})
    _, obj = tag.object_points()
    cam = _camera()
    T = se3.T_from_rotvec([-0.02, 0.01, 0.8], [0.15, 0.1, 0.4])
    rng = np.random.default_rng(3)
    uv = cam.project(obj @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.2, (4, 2))
    p = estimate_board_pose(FakeDetection("t.png", True, None, uv, obj), cam, board=tag)
    assert len(p.candidates) == 2 and p.candidates[1]["second_pnp"]
    assert p.candidates[1]["rms_px"] <= 2.0
    assert se3.rotation_error_deg(p.candidates[0]["T_cam_board"], p.candidates[1]["T_cam_board"]) > 1
