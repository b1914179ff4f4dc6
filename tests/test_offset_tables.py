"""The offset search's shortcuts give the numbers of the plain computations: the interpolation
table (`PoseTable`) those of `interpolate_poses` / `slerp_poses`, the lag-pair angles from traces
and cross products those of `rotation_angle_rad` on the products, the lag problem's kept robot
motions those computed afresh."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.associate.at_offset import LagProblem
from pipeline.associate.interpolate import PoseTable, interpolate_poses, slerp_poses
from pipeline.core import se3
from pipeline.sim.streams import simulate_streams


def _stream(rng, n):
    R = se3.so3_exp(np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0))
    T = se3.make_T(R, rng.normal(size=(n, 3)))
    t = np.cumsum(rng.uniform(0.001, 0.003, n))
    t[n // 2:] += 0.5                   # a hole in the log
    return T, t


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 400))
def test_pose_table_is_interpolate_poses(seed, n):
    rng = np.random.default_rng(seed)
    T, t = _stream(rng, n)
    tq = rng.uniform(t[0] - 0.1, t[-1] + 0.1, 300)
    tq[:5] = t[rng.integers(0, n, 5)]   # exact hits
    tq[5] = np.nan
    table = PoseTable(T, t)
    a, b = interpolate_poses(T, t, tq), table.interpolate(tq)
    # To rounding: the table's whole-interval stack and a per-query stack may round apart.
    same = dict(rtol=0, atol=1e-15, equal_nan=True)
    assert np.allclose(a.T, b.T, **same) and np.array_equal(a.keep, b.keep)
    assert a.reasons == b.reasons
    ok = np.isfinite(tq)
    assert np.allclose(slerp_poses(T, t, tq[ok])[0], table.poses(tq[ok])[0], **same)
    assert np.allclose(table.rotations(tq[ok]), table.poses(tq[ok])[0][:, :3, :3], **same)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-7, 1e-3, 0.3, 1.0, 3.1]))
def test_relative_angle_is_the_products_angle(seed, scale):
    rng = np.random.default_rng(seed)
    R1 = se3.so3_exp(rng.normal(size=(200, 3)))
    w = rng.normal(size=(200, 3))
    w *= scale / np.linalg.norm(w, axis=1, keepdims=True)
    R2 = R1 @ se3.so3_exp(w)
    plain = se3.rotation_angle_rad(np.swapaxes(R2, -1, -2) @ R1)
    assert np.allclose(se3.relative_angle_rad(R2, R1), plain, rtol=1e-9, atol=1e-12)
    assert np.allclose(se3.relative_angle_rad(R2, R1), np.minimum(scale, np.pi), rtol=1e-6, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 300),
       step=st.sampled_from([1e-9, 1e-5, 0.01, 0.3, 3.0]))
def test_the_tables_quaternions_are_its_rotations(seed, n, step):
    rng = np.random.default_rng(seed)
    R = se3.so3_exp(np.cumsum(rng.normal(size=(n, 3)) * step, axis=0))
    t = np.cumsum(rng.uniform(0.001, 0.003, n))
    table = PoseTable(se3.make_T(R, rng.normal(size=(n, 3))), t)
    tq = rng.uniform(t[0], t[-1], 200)
    tq[:5] = t[rng.integers(0, n, 5)]
    q = table.rotation_quats(tq)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.allclose(se3.so3_from_quat_xyzw(q), table.rotations(tq), atol=1e-12)
    i, j = rng.integers(0, len(tq), 100), rng.integers(0, len(tq), 100)
    flip = np.where(rng.random((100, 1)) < 0.5, -1.0, 1.0)      # either sign is the rotation
    Rq = table.rotations(tq)
    assert np.allclose(se3.relative_angle_quat_rad(q[j] * flip, q[i]),
                       se3.relative_angle_rad(Rq[j], Rq[i]), atol=1e-12)


def test_lag_problem_motions_kept_per_offset_are_fresh_ones():
    s = simulate_streams(1, robot_hz=250.0, cam_hz=30.0, offset_s=0.05, duration_s=6.0)
    args = (s.robot_T_base_tcp, s.robot_t_s, s.cam_T_cam_board, s.cam_t_s, s.setup, (0.5, 1.0),
            0.0, 0.1)
    kept, fresh = LagProblem(*args), LagProblem(*args)
    for o in (0.02, 0.05, 0.02, 0.07, 0.05):
        A = kept.A_at(o)
        assert not A.flags.writeable
        assert np.array_equal(A, LagProblem(*args).A_at(o))
    assert np.array_equal(kept.A_at(0.05), fresh.A_at(0.05))
