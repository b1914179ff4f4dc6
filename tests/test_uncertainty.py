"""Bootstrap and leave-one-out on seeded synthetic data whose truth is known."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures.scenes import make_scene
from pipeline.core import se3
from pipeline.core.errors import SolveError
from pipeline.assess.uncertainty import (bootstrap, error_at_distance_mm, leave_one_out,
                                         working_distance_m)


def _park(T_base_tcp, T_cam_board):
    """Stand-in solver (OpenCV's Park-Martin), eye-in-hand: X = T_tcp_cam."""
    import cv2

    R, t = cv2.calibrateHandEye(T_base_tcp[:, :3, :3], T_base_tcp[:, :3, 3],
                                T_cam_board[:, :3, :3], T_cam_board[:, :3, 3],
                                method=cv2.CALIB_HAND_EYE_PARK)
    return se3.make_T(R, t.ravel())


def _dataset(seed, n=15, rot_noise_deg=0.05, trans_noise_mm=0.3, outlier=None):
    """Eye-in-hand scene (fixtures.scenes), board-pose noise of RMS size rot_noise_deg and
    trans_noise_mm (per axis: those over sqrt(3))."""
    s = make_scene(n, seed, "eye-in-hand", depth_m=(0.4, 0.6),
                   camera_noise_deg=rot_noise_deg / np.sqrt(3),
                   camera_noise_mm=trans_noise_mm / np.sqrt(3))
    T_base_tcp, T_cam_board, X = s.T_base_tcp, s.T_cam_board.copy(), s.X
    if outlier is not None:
        T_cam_board[outlier] = T_cam_board[outlier] @ se3.T_from_rotvec([0.02, 0, 0], [0, 0.03, 0])
    return T_base_tcp, T_cam_board, X


def test_deviation_signs_and_units():
    X = se3.T_from_rotvec([0.1, 0.2, 0.3], [0.1, 0.2, 0.3])
    Xb = X @ se3.T_from_rotvec([0, 0, 0], [0, 0, np.radians(1.0)])
    Xb[:3, 3] += [0.001, 0, 0]
    d = se3.deviation_deg_mm(X, Xb)
    np.testing.assert_allclose(d, [0, 0, 1.0, 1.0, 0, 0], atol=1e-9)


def test_bootstrap_covers_truth_on_seeded_data():
    covered_rot = covered_trans = 0
    trials = 12
    for seed in range(trials):
        Tb, Tc, X_true = _dataset(seed)
        X = _park(Tb, Tc)
        u = bootstrap(Tb, Tc, X, _park, count=80, seed=seed)
        assert u.count + u.failed == 80 and u.count >= 70
        assert u.subsample == 8 and u.seed == seed
        covered_rot += se3.rotation_error_deg(X_true, X) <= u.rotation_deg
        covered_trans += se3.translation_error_mm(X_true, X) <= u.translation_mm
        # Honest, not inflated: within a factor ~10 of the actual scale of the error.
        assert u.rotation_deg < 0.5 and u.translation_mm < 20
    # 95 % intervals: allow a miss or two in 12 trials, not more.
    assert covered_rot >= trials - 2, covered_rot
    assert covered_trans >= trials - 2, covered_trans


def test_bootstrap_is_seeded_and_scales_with_noise():
    Tb, Tc, _ = _dataset(1)
    X = _park(Tb, Tc)
    a = bootstrap(Tb, Tc, X, _park, count=40, seed=7)
    b = bootstrap(Tb, Tc, X, _park, count=40, seed=7)
    assert a.rotation_deg == b.rotation_deg and a.translation_mm == b.translation_mm
    d = a.as_dict()
    assert d["count"] == 40 and d["seed"] == 7 and "bootstrap" in d["method"]
    Tb2, Tc2, _ = _dataset(1, rot_noise_deg=0.5, trans_noise_mm=3.0)
    c = bootstrap(Tb2, Tc2, _park(Tb2, Tc2), _park, count=40, seed=7)
    assert c.rotation_deg > 3 * a.rotation_deg and c.translation_mm > 3 * a.translation_mm


def test_noise_free_data_has_no_spread():
    Tb, Tc, X_true = _dataset(2, rot_noise_deg=0.0, trans_noise_mm=0.0)
    u = bootstrap(Tb, Tc, _park(Tb, Tc), _park, count=20, seed=0)
    assert u.rotation_deg < 1e-6 and u.translation_mm < 1e-4


def test_failures_are_counted_not_fatal():
    Tb, Tc, _ = _dataset(3)
    X = _park(Tb, Tc)
    calls = {"n": 0}

    def flaky(a, b):
        calls["n"] += 1
        if calls["n"] % 4 == 0:
            raise SolveError("degenerate subset")
        return _park(a, b)

    u = bootstrap(Tb, Tc, X, flaky, count=20, seed=0)
    assert u.failed == 5 and u.count == 15
    with pytest.raises(SolveError):
        bootstrap(Tb[:3], Tc[:3], X, _park)


def test_leave_one_out_finds_the_bad_sample():
    Tb, Tc, _ = _dataset(4, n=12, outlier=5)
    X = _park(Tb, Tc)
    names = [f"img{i:02d}.png" for i in range(12)]
    inf = leave_one_out(Tb, Tc, X, _park, names=names)
    assert inf.order[0] == 5
    rows = inf.as_list()
    assert rows[5]["image"] == "img05.png"
    assert rows[5]["rotation_deg"] > 3 * np.median(inf.rotation_deg)


def test_working_distance():
    Tb, Tc, _ = _dataset(5)
    d = working_distance_m(Tc)
    assert 0.35 < d < 0.75
    assert error_at_distance_mm(1.0, 2.0, 0.5) == pytest.approx(2.0 + 500 * np.pi / 180)


# ----------------------------------------------------------------------------------- the verdict

from pipeline.assess.verdict import Thresholds, judge  # noqa: E402


def test_verdict_levels_and_reasons():
    good = judge(rotation_deg=0.05, translation_mm=0.5, working_distance_m=0.5, samples_used=15,
                 solver_distances={"tsai": {"rotation_deg": 0.01, "translation_mm": 0.2}},
                 reprojection_px=0.3)
    assert good.level == "good" and good.passed and good.reasons == ()
    assert good.figures["at_distance_mm"] == pytest.approx(0.5 + 500 * np.radians(0.05))
    # 0.3 deg at 1 m is 5.2 mm: usable, and the reason names the figure.
    usable = judge(rotation_deg=0.3, translation_mm=0.0, working_distance_m=1.0, samples_used=15)
    assert usable.level == "usable" and usable.passed and "5.24 mm" in usable.reasons[0]
    bad = judge(rotation_deg=0.05, translation_mm=40.0, working_distance_m=0.5, samples_used=4)
    assert bad.level == "unreliable" and not bad.passed and len(bad.reasons) == 2
    degenerate = judge(rotation_deg=0.01, translation_mm=0.1, samples_used=20,
                       observability={"degenerate": True, "reason": "one rotation axis"})
    assert degenerate.level == "unreliable" and "one rotation axis" in degenerate.reasons[0]
    spread = judge(rotation_deg=0.01, translation_mm=0.1, samples_used=20,
                   solver_distances={m: {"rotation_deg": 3.0, "translation_mm": 50.0} for m in "abc"})
    assert spread.level == "unreliable" and "solvers" in spread.reasons[0]
    assert judge(rotation_deg=None, translation_mm=None).level == "unreliable"
    d = bad.as_dict()
    assert d["level"] == "unreliable" and d["thresholds"]["usable_at_distance_mm"] == 10.0


def test_thresholds_from_config():
    th = Thresholds.from_mapping({"good_at_distance_mm": 1.0})
    assert judge(rotation_deg=0.01, translation_mm=2.0, thresholds=th).level == "usable"
    from pipeline.core.errors import InputError
    with pytest.raises(InputError, match="unknown verdict threshold"):
        Thresholds.from_mapping({"good_mm": 1.0})
    with pytest.raises(ValueError):
        Thresholds(good_rotation_deg=5.0)


def test_shared_error_enters_through_the_camera_hook():
    """A tilt common to every board pose (what a principal-point error does) biases X; resampling
    alone cannot see it, the camera_poses hook drawing that tilt from its spread does."""
    Tb, Tc, X_true = _dataset(6, rot_noise_deg=0.01, trans_noise_mm=0.05)
    sigma_rad = np.radians(0.05)
    tilt = se3.T_from_rotvec([0, 0, 0], [sigma_rad, -sigma_rad, 0])     # ~1.4 sigma, fixed
    Tc_biased = tilt @ Tc
    X = _park(Tb, Tc_biased)
    err = se3.rotation_error_deg(X_true, X)
    assert err > 0.05
    plain_u = bootstrap(Tb, Tc_biased, X, _park, count=60, seed=0)
    assert plain_u.rotation_deg < err                       # blind to the shared error

    def redraw(rng, idx):
        w = rng.normal(0, sigma_rad, 3) * [1, 1, 0]
        return se3.T_from_rotvec([0, 0, 0], w) @ Tc_biased[idx]

    u = bootstrap(Tb, Tc_biased, X, _park, count=60, seed=0, camera_poses=redraw,
                  camera_note="a common camera tilt")
    assert u.rotation_deg >= err and u.rotation_deg < 10 * err
    assert "common camera tilt" in u.as_dict()["method"] and u.as_dict()["also_drawn"]
