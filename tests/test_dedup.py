"""Deduplication filters on constructed cases: the right samples go, each with the right reason."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.core import se3
from pipeline.core.reasons import Reason, count_reasons
from pipeline.associate.dedup import (combine, identical_images, moving_fast,
                            near_identical_poses, repeated_timestamps, robot_speed)


def test_identical_images_keep_the_first_copy():
    names = ["a.png", "b.png", "c.png", "d.png", "e.png"]
    keep, reasons = identical_images(["h1", "h2", "h1", "h3", "h2"], names)
    assert keep.tolist() == [True, True, False, True, False]
    assert reasons[0] is None and reasons[1] is None and reasons[3] is None
    assert str(reasons[2]) == "identical-image: same sha256 as 'a.png'"
    assert str(reasons[4]) == "identical-image: same sha256 as 'b.png'"
    keep, _ = identical_images([None, None, "", ""])
    assert keep.all()


def test_repeated_timestamps_with_tolerance():
    t = [0.0, 0.1, 0.1, 0.2, 0.2000004, 0.35]
    keep, reasons = repeated_timestamps(t)
    assert keep.tolist() == [True, True, False, True, True, True]
    assert str(reasons[2]).startswith("repeated-timestamp:") and "sample 1" in str(reasons[2])
    keep, reasons = repeated_timestamps(t, tol_s=1e-6)
    assert keep.tolist() == [True, True, False, True, False, True]
    assert "sample 3" in str(reasons[4])


def _repeats_of_every_kept_stamp(t, tol_s):
    """repeated_timestamps' rule as stated: each stamp against every kept one, the nearest (the
    earliest kept on a tie) named."""
    keep, named, kept = [], [], []
    for i, ti in enumerate(t):
        d = [abs(t[k] - ti) for k in kept]
        k = min(range(len(kept)), key=lambda m: (d[m], kept[m])) if kept else None
        if k is not None and d[k] <= tol_s:
            keep.append(False)
            named.append(kept[k])
            continue
        keep.append(True)
        named.append(None)
        kept.append(i)
    return keep, named


@settings(max_examples=100, deadline=None)
@given(t=st.lists(st.sampled_from([0.0, 0.1, 0.1000004, 0.2, 0.3, 0.2999995, 1.0, -0.5]) |
                  st.floats(-2.0, 2.0), max_size=60),
       tol_s=st.sampled_from([0.0, 1e-6, 0.05, 0.15]))
def test_repeated_timestamps_as_against_every_kept_stamp(t, tol_s):
    keep, reasons = repeated_timestamps(t, tol_s=tol_s)
    want, named = _repeats_of_every_kept_stamp(t, tol_s)
    assert keep.tolist() == want
    for r, k in zip(reasons, named):
        assert (r is None) == (k is None)
        if k is not None:
            assert f"equals sample {k} (" in str(r)


def _pose(deg_about_z, x_m):
    return se3.T_from_rotvec([x_m, 0.0, 0.5], [0.0, 0.0, np.radians(deg_about_z)])


def test_near_identical_poses_need_both_rotation_and_translation_close():
    T = np.stack([_pose(0, 0.0),
                  _pose(0.5, 0.001),     # close to 0 in both: dropped
                  _pose(0.5, 0.010),     # same rotation, 10 mm away: kept
                  _pose(3.0, 0.0),       # 3 deg away: kept
                  _pose(3.2, 0.0105),    # 0.2 deg from 3 but 10.5 mm away: kept
                  _pose(0.2, 0.0005)])   # close to 0 again after others: dropped
    keep, reasons = near_identical_poses(T, min_rot_deg=1.0, min_trans_m=0.002)
    assert keep.tolist() == [True, False, True, True, True, False]
    assert str(reasons[1]).startswith("near-identical-pose: 0.500 deg and 1.000 mm from kept sample 0")
    assert "from kept sample 0" in str(reasons[5])


def test_near_identical_compares_with_kept_not_dropped_samples():
    # 0 kept; 1 dropped (close to 0); 2 is close to 1 but not to 0: kept, since 1 is gone.
    T = np.stack([_pose(0, 0.0), _pose(0.6, 0.0), _pose(1.2, 0.0)])
    keep, _ = near_identical_poses(T, min_rot_deg=1.0, min_trans_m=0.002)
    assert keep.tolist() == [True, False, True]


def _linear_stream(speed_m_s, rate_deg_s, hz=125.0, duration_s=4.0):
    t = np.arange(0, duration_s, 1 / hz)
    T = se3.T_from_rotvec(np.stack([speed_m_s * t, np.zeros_like(t), np.full_like(t, 0.4)], 1),
                          np.stack([np.zeros_like(t), np.zeros_like(t), np.radians(rate_deg_s) * t], 1))
    return T, t


def test_robot_speed_from_the_stream():
    T, t = _linear_stream(0.1, 20.0)
    lin, ang, valid = robot_speed(T, t, np.array([1.0, 2.0, 3.5, 10.0]))
    np.testing.assert_allclose(lin[:3], 0.1, rtol=1e-9)
    np.testing.assert_allclose(np.degrees(ang[:3]), 20.0, rtol=1e-9)
    assert valid.tolist() == [True, True, True, False]


def test_moving_fast_drops_blurred_samples_with_reason():
    t = np.arange(0, 6, 1 / 125)
    # Still for 2 s, then 0.2 m/s linear, then still and turning at 30 deg/s.
    x = np.where(t < 2, 0.0, np.where(t < 4, 0.2 * (t - 2), 0.4))
    yaw = np.where(t < 4, 0.0, np.radians(30.0) * (t - 4))
    T = se3.T_from_rotvec(np.stack([x, 0 * t, 0 * t + 0.4], 1), np.stack([0 * t, 0 * t, yaw], 1))
    ts = np.array([1.0, 3.0, 5.0, 1.5, 7.0])
    keep, reasons = moving_fast(T, t, ts, max_linear_m_s=0.05, max_angular_deg_s=5.0,
                                names=["s0", "s1", "s2", "s3", "s4"])
    assert keep.tolist() == [True, False, False, True, False]
    assert str(reasons[1]).startswith("moving-fast: 0.2000 m/s")
    assert str(reasons[2]).startswith("moving-fast: 0.0000 m/s, 30.000 deg/s")
    assert str(reasons[4]).startswith("outside-robot-log:")


def test_combine_keeps_the_first_reason_and_counts():
    R = Reason
    r1 = (np.array([True, False, True, False]),
          [None, R("identical-image", "x"), None, R("identical-image", "y")])
    r2 = (np.array([True, False, False, True]), [None, R("moving-fast", "z"), R("moving-fast", "w"), None])
    keep, reasons = combine(r1, r2)
    assert keep.tolist() == [True, False, False, False]
    assert [None if r is None else str(r) for r in reasons] == [
        None, "identical-image: x", "moving-fast: w", "identical-image: y"]
    assert count_reasons(reasons) == {"identical-image": 2, "moving-fast": 1}
    with pytest.raises(ValueError):
        combine(r1, (np.ones(3, bool), [None] * 3))
    with pytest.raises(ValueError, match="without a Reason"):
        combine((np.array([False]), ["free text"]))


def test_filters_never_shorten_and_reasons_align():
    rng = np.random.default_rng(0)
    n = 40
    T = se3.T_from_rotvec(rng.normal(0, 0.002, (n, 3)), rng.normal(0, 0.02, (n, 3)))
    keep, reasons = near_identical_poses(T, 1.0, 0.002)
    assert len(keep) == len(reasons) == n
    assert all((r is None) == k for k, r in zip(keep, reasons))
    assert keep[0] and 0 < keep.sum() < n


def test_a_stamp_that_is_not_a_number_repeats_none_and_hides_no_later_repeat():
    keep, _ = repeated_timestamps([0.0, float("nan"), 0.0, 1.0, 1.0])
    assert keep.tolist() == [True, True, False, True, False]
