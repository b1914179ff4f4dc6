"""The stream simulator: seeded, rates and clocks as asked, and ground truth that holds."""

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.sim.streams import StreamSet, simulate_streams, ur_forward
from pipeline.associate.at_offset import pair_at_offset


def test_ur5_zero_configuration_matches_published_kinematics():
    # UR5 at q = 0 (standard DH): x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    T = ur_forward(np.zeros(6), "ur5")
    np.testing.assert_allclose(T[:3, 3], [-0.425 - 0.39225, -(0.10915 + 0.0823), 0.089159 - 0.09465],
                               atol=1e-9)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)


def test_same_seed_same_streams_other_seed_differs():
    a, b, c = simulate_streams(5), simulate_streams(5), simulate_streams(6)
    np.testing.assert_array_equal(a.robot_T_base_tcp, b.robot_T_base_tcp)
    np.testing.assert_array_equal(a.cam_t_s, b.cam_t_s)
    assert not np.allclose(a.robot_T_base_tcp[100], c.robot_T_base_tcp[100])


@pytest.mark.parametrize("robot_hz,cam_hz", [(125, 10), (500, 60), (125, 30)])
def test_rates_drops_and_jitter(robot_hz, cam_hz):
    s = simulate_streams(2, robot_hz=robot_hz, cam_hz=cam_hz, jitter_s=0.003, drop_fraction=0.2,
                         duration_s=20.0)
    np.testing.assert_allclose(np.diff(s.robot_t_s), 1.0 / robot_hz, rtol=1e-9)
    true_dt = np.diff(s.cam_t_true_s)
    # Frame instants lie on the camera's grid; drops leave whole multiples of its period.
    k = true_dt * cam_hz
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    n_grid = round((s.cam_t_true_s[-1] - s.cam_t_true_s[0]) * cam_hz) + 1
    assert 0.1 < 1 - len(s.cam_t_s) / n_grid < 0.3
    jitter = s.cam_t_s - s.cam_t_true_s
    assert 0.002 < np.std(jitter) < 0.004 and abs(np.mean(jitter)) < 0.001
    assert np.all(np.diff(s.cam_t_s) > 0)


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
@pytest.mark.parametrize("trajectory", ["joint", "stop-and-go", "se3"])
def test_ground_truth_chain_is_constant_without_noise(setup, trajectory):
    offset = 0.137
    s = simulate_streams(3, setup=setup, trajectory=trajectory, robot_hz=500, offset_s=offset,
                         jitter_s=0.0, cam_rot_noise_deg=0, cam_trans_noise_m=0,
                         robot_rot_noise_deg=0, robot_trans_noise_m=0)
    # t_robot = t_cam + offset_s: the robot at the exposure instant, interpolated from 500 Hz.
    T_r, valid = pair_at_offset(s.robot_T_base_tcp, s.robot_t_s, s.cam_t_true_s, offset)
    assert valid.all()
    if setup == "eye-in-hand":
        chain = T_r @ s.X @ s.cam_T_cam_board                      # T_base_board
    else:
        chain = se3.inv(T_r) @ s.X @ s.cam_T_cam_board             # T_tcp_board
    assert np.max(se3.rotation_error_deg(s.T_fixed, chain)) < 0.002
    assert np.max(se3.translation_error_mm(s.T_fixed, chain)) < 0.02
    # A wrong sign of the offset breaks the chain: the convention is pinned down.
    T_w, _ = pair_at_offset(s.robot_T_base_tcp, s.robot_t_s, s.cam_t_true_s, -offset)
    wrong = (T_w @ s.X @ s.cam_T_cam_board if setup == "eye-in-hand"
             else se3.inv(T_w) @ s.X @ s.cam_T_cam_board)
    assert np.median(se3.rotation_error_deg(s.T_fixed, wrong)) > 1.0


def test_motion_is_ur_like_and_board_in_front_of_camera():
    s = simulate_streams(4, robot_hz=125, cam_hz=30)
    R = s.robot_T_base_tcp[:, :3, :3]
    w = se3.rotation_angle_rad(np.swapaxes(R[:-1], -1, -2) @ R[1:]) * 125
    v = np.linalg.norm(np.diff(s.robot_T_base_tcp[:, :3, 3], axis=0), axis=1) * 125
    assert 5 < np.degrees(w.mean()) < 60 and np.degrees(w.max()) < 120
    assert 0.005 < v.mean() < 0.5
    z = s.cam_T_cam_board[:, 2, 3]
    assert np.all(z > 0.1) and np.all(z < 1.5)


def test_stop_and_go_dwells_and_moves():
    s = simulate_streams(5, trajectory="stop-and-go", robot_hz=125, duration_s=20.0,
                         robot_rot_noise_deg=0, robot_trans_noise_m=0)
    R = s.robot_T_base_tcp[:, :3, :3]
    w = np.degrees(se3.rotation_angle_rad(np.swapaxes(R[:-1], -1, -2) @ R[1:])) * 125
    still = w < 0.01
    assert 0.1 < still.mean() < 0.6            # dwells take a good share of the time
    assert np.percentile(w, 95) > 10.0         # and the moves are real motions


def test_noise_levels_match_parameters():
    kw = dict(jitter_s=0.0, robot_rot_noise_deg=0, robot_trans_noise_m=0)
    clean = simulate_streams(7, cam_rot_noise_deg=0, cam_trans_noise_m=0, **kw)
    noisy = simulate_streams(7, cam_rot_noise_deg=0.2, cam_trans_noise_m=0.001, **kw)
    rot = se3.rotation_error_deg(clean.cam_T_cam_board, noisy.cam_T_cam_board)
    # Per-axis std 0.2 deg -> angle RMS 0.2 * sqrt(3).
    assert 0.25 < np.sqrt(np.mean(rot ** 2)) < 0.45


def test_invalid_arguments_are_refused():
    with pytest.raises(ValueError):
        simulate_streams(0, setup="eye-on-hand")
    with pytest.raises(ValueError):
        simulate_streams(0, trajectory="spline")
    s = simulate_streams(0, duration_s=4.0)
    with pytest.raises(ValueError):
        StreamSet(setup=s.setup, robot_T_base_tcp=s.robot_T_base_tcp, robot_t_s=s.robot_t_s[::-1],
                  cam_T_cam_board=s.cam_T_cam_board, cam_t_s=s.cam_t_s, cam_t_true_s=s.cam_t_true_s,
                  X=s.X, T_fixed=s.T_fixed, offset_s=s.offset_s)
