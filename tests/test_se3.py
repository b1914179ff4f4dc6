"""Property tests of the SE(3) core: round trips, small-angle and near-pi limits, Jacobians, adjoint,
edge conversions against SciPy and against the convention rules (conventions.md)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.core import se3
from pipeline.core.errors import InputError

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
vec6 = arrays(np.float64, 6, elements=finite)
angles = st.floats(0.0, np.pi, allow_nan=False)


# No deadline (a loaded machine must not fail a correct example for being slow) and a fixed
# sequence of examples, so every run of the suite checks the same cases.
steady = settings(deadline=None, derandomize=True)


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


@steady
@given(vec3, angles)
def test_so3_log_inverts_exp_over_the_whole_angle_range(axis, angle):
    omega = unit(axis) * angle
    R = se3.so3_exp(omega)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    back = se3.so3_log(R)
    assert np.allclose(se3.so3_exp(back), R, atol=1e-9)
    if angle < np.pi - 1e-6:  # at pi the axis sign is a free choice
        assert np.allclose(back, omega, atol=1e-8)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 9.9e-5, 1.01e-4, 1e-3])
def test_small_angle_limits_match_the_closed_forms(angle):
    omega = unit(np.array([0.3, -0.5, 0.8])) * angle
    R = se3.so3_exp(omega)
    assert np.allclose(se3.so3_log(R), omega, atol=1e-15, rtol=1e-9)
    # J_l against its defining series I + K/2 + K^2/6 to third order
    K = se3.skew(omega)
    series = np.eye(3) + K / 2 + K @ K / 6 + K @ K @ K / 24
    assert np.allclose(se3.left_jacobian(omega), series, atol=1e-12)
    assert np.allclose(se3.left_jacobian(omega) @ se3.left_jacobian_inv(omega), np.eye(3), atol=1e-12)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 1, 1],
                                  [-1, 1, -1], [1, 1e-9, 0], [1e-7, 1, 1e-7], [0.3, -0.5, 0.8],
                                  [-0.59373225, -0.25445668, -0.76337004]])
def test_so3_log_at_exactly_pi_is_accurate(axis):
    """At the float closest to pi the log is the rotation's own axis (either sign) times pi, to the
    last digits: no 1e-8 lost on the axis nor on the angle."""
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    R = se3.so3_exp(n * np.pi)
    back = se3.so3_log(R)
    assert abs(np.linalg.norm(back) - np.pi) < 1e-12
    assert min(np.abs(back - n * np.pi).max(), np.abs(back + n * np.pi).max()) < 1e-12
    assert np.abs(se3.so3_exp(back) - R).max() < 1e-12


@pytest.mark.parametrize("eps", [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 2e-3])
def test_near_pi_log_recovers_the_rotation(eps):
    rng = np.random.default_rng(3)
    for _ in range(20):
        omega = unit(rng.normal(size=3)) * (np.pi - eps)
        R = se3.so3_exp(omega)
        back = se3.so3_log(R)
        assert np.isclose(np.linalg.norm(back), np.pi - eps, atol=1e-7)
        assert np.allclose(se3.so3_exp(back), R, atol=1e-8)


@steady
@given(vec6)
def test_se3_exp_log_round_trip(xi):
    xi = xi.copy()
    xi[:3] = unit(xi[:3]) * min(np.linalg.norm(xi[:3]), 3.0)  # keep the angle below pi
    T = se3.se3_exp(xi)
    assert np.allclose(se3.se3_log(T), xi, atol=1e-8)
    assert np.allclose(se3.se3_exp(se3.se3_log(T)), T, atol=1e-10)


def test_se3_exp_matches_the_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(0)
    for xi in rng.normal(size=(20, 6)):
        assert np.allclose(se3.se3_exp(xi), expm(se3.hat_se3(xi)), atol=1e-11)


def test_stacks_equal_loops():
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(7, 6))
    T = se3.se3_exp(xi)
    assert T.shape == (7, 4, 4)
    for k in range(7):
        assert np.allclose(T[k], se3.se3_exp(xi[k]))
        assert np.allclose(se3.inv(T)[k], np.linalg.inv(T[k]), atol=1e-12)
    assert se3.se3_log(T.reshape(7, 1, 4, 4)).shape == (7, 1, 6)


@given(vec6, vec6)
@settings(max_examples=50, deadline=None, derandomize=True)
def test_adjoint_conjugates_twists(a, b):
    T = se3.se3_exp(a)
    lhs = T @ se3.hat_se3(b) @ se3.inv(T)
    assert np.allclose(lhs, se3.hat_se3(se3.adjoint(T) @ b), atol=1e-9 * (1 + np.abs(lhs).max()))


def test_composition_reads_left_to_right():
    rng = np.random.default_rng(2)
    T_a_b, T_b_c = se3.se3_exp(rng.normal(size=(2, 6)))
    p_c = np.array([0.1, -0.2, 0.3, 1.0])
    assert np.allclose(se3.compose(T_a_b, T_b_c) @ p_c, T_a_b @ (T_b_c @ p_c))


def test_project_to_so3_gives_nearest_rotation():
    rng = np.random.default_rng(4)
    R = se3.so3_exp(rng.normal(size=(50, 3)))
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    P = se3.project_to_so3(noisy)
    assert np.allclose(np.swapaxes(P, -1, -2) @ P, np.eye(3), atol=1e-12)
    assert np.all(np.linalg.det(P) > 0)
    assert np.all(se3.rotation_error_deg(se3.make_T(R, np.zeros(3)), se3.make_T(P, np.zeros(3))) < 0.2)
    # a reflection is mapped to a proper rotation
    assert np.linalg.det(se3.project_to_so3(np.diag([1.0, 1.0, -1.0]))) > 0


def test_conversions_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    rv = rng.normal(size=(30, 3))
    t = rng.normal(size=(30, 3))
    T = se3.T_from_rotvec(t, rv)
    assert np.allclose(T[:, :3, :3], Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    q = se3.quat_xyzw_from_T(T)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(se3.T_from_quat_xyzw(t, q), T, atol=1e-12)
    assert np.allclose(se3.T_from_quat_wxyz(t, se3.quat_wxyz_from_T(T)), T, atol=1e-12)
    e = Rotation.from_rotvec(rv).as_euler("ZYX", degrees=True)
    assert np.allclose(se3.T_from_euler_deg(t, e, "ZYX"), T, atol=1e-10)


def test_ur_pose_forms_round_trip():
    p = np.array([0.4, -0.1, 0.3, 0.2, -2.9, 0.1])
    T = se3.T_from_ur_pose(p)
    assert np.allclose(se3.ur_pose_from_T(T), p, atol=1e-12)
    text = se3.ur_pose_string_from_T(T)
    assert text.startswith("p[") and text.endswith("]")
    assert np.allclose(se3.T_from_ur_pose_string(text), T, atol=1e-6)


@pytest.mark.parametrize("bad", ["p[1, 2, 3]", "x", "p[a, b, c, d, e, f]", ""])
def test_bad_ur_literal_is_an_input_error(bad):
    with pytest.raises(InputError, match="expected a UR pose"):
        se3.T_from_ur_pose_string(bad)


def test_non_unit_quaternion_and_bad_euler_order_are_rejected():
    with pytest.raises(InputError, match="unit quaternion"):
        se3.T_from_quat_xyzw([0, 0, 0], [0, 0, 0, 2.0])
    with pytest.raises(InputError, match="Euler order"):
        se3.T_from_euler_deg([0, 0, 0], [1, 2, 3], "xYz")


def test_check_transform_repairs_drift_and_rejects_garbage():
    T = se3.T_from_rotvec([1, 2, 3], [0.1, 0.2, 0.3])
    drift = T.copy()
    drift[:3, :3] *= 1 + 1e-5
    fixed = se3.check_transform(drift)
    assert np.allclose(fixed[:3, :3].T @ fixed[:3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(InputError, match="rotation matrix"):
        se3.check_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="finite"):
        se3.check_transform(np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="4x4"):
        se3.check_transform(np.eye(3))
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InputError, match="det R"):
        se3.check_transform(mirror)


def test_error_metrics_are_geodesic_and_millimetres():
    T = se3.T_from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    U = se3.T_from_rotvec([0.003, 0.004, 0.0], [0.0, 0.0, np.radians(170.0)])
    assert np.isclose(se3.rotation_error_deg(T, U), 170.0)
    assert np.isclose(se3.translation_error_mm(T, U), 5.0)


def test_se3_exp_of_one_twist_equals_the_stacked_path():
    """The single-twist fast path: the stacked closed forms' values, series below 1e-4 rad too."""
    rng = np.random.default_rng(61)
    for scale in np.geomspace(1e-9, 3.0, 60):
        xi = rng.normal(size=6) * scale
        np.testing.assert_allclose(se3.se3_exp(xi), se3.se3_exp(xi[None])[0], atol=1e-14)
    assert se3.se3_exp(np.zeros(6)).tolist() == np.eye(4).tolist()
    for shape in [(1, 6), (2, 6), (1, 2, 6), (2, 1, 6), (3, 6)]:
        xi = rng.normal(size=shape)
        ref = np.stack([se3.se3_exp(x[None])[0] for x in xi.reshape(-1, 6)]).reshape(
            shape[:-1] + (4, 4))
        out = se3.se3_exp(xi)
        assert out.shape == shape[:-1] + (4, 4)
        np.testing.assert_allclose(out, ref, atol=1e-14)
