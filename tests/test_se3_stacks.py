"""The stacked forms of pipeline.core.se3 that a long robot log goes through: Rodrigues block by
block, written into the poses (T_from_rotvec), the rotation defects, the projection in place; and
the property the pose reader relies on to check only matrices read from a file: rotations built
from rotation vectors, unit quaternions or Euler angles are rotations to rounding."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.core import se3

steady = settings(deadline=None, derandomize=True, max_examples=200)
# The pose reader's bound on a rotation angle (pipeline.poses.interpret._ANGLE_LIMIT).
ANGLE_LIMIT = 1e4


def _rotvecs(rng, n):
    """Rotation vectors over every regime: series (< 1e-4), small, general, near pi, huge."""
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return w * rng.choice([0.0, 1e-9, 5e-5, 1.01e-4, 1e-2, 1.0, np.pi - 1e-6, 50.0, ANGLE_LIMIT],
                          size=(n, 1))


def _same(a, b):
    # To rounding, not to the bit: a stack's SIMD body and its tail may round apart by an ulp.
    np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("n", [1, 7, 4096, 4097, 10_000])
def test_t_from_rotvec_is_make_t_of_so3_exp(n):
    rng = np.random.default_rng(n)
    w, t = _rotvecs(rng, n), rng.normal(size=(n, 3))
    R = se3.so3_exp(w)
    _same(se3.T_from_rotvec(t, w), se3.make_T(R, t))
    # one vector, a stack with two leading axes, and a broadcast translation
    _same(se3.so3_exp(w[0]), R[0])
    _same(se3.so3_exp(w.reshape(-1, 1, 3)), R.reshape(-1, 1, 3, 3))
    _same(se3.T_from_rotvec(t[0], w), se3.make_T(R, t[0]))


@steady
@given(arrays(np.float64, (3, 3), elements=st.floats(-3, 3, allow_nan=False)))
def test_rotation_defects_are_the_definition(M):
    ortho, det = se3.rotation_defects(M)
    ref_ortho = np.linalg.norm(M.T @ M - np.eye(3))
    assert ortho == pytest.approx(ref_ortho, rel=1e-12, abs=1e-13)
    with np.errstate(divide="ignore", invalid="ignore"):     # a singular M's LU: no warning
        ref_det = np.linalg.det(M)
    assert det == pytest.approx(ref_det, rel=1e-12, abs=1e-13)


def test_rotation_defects_of_a_stack_equal_one_by_one():
    rng = np.random.default_rng(1)
    M = se3.so3_exp(_rotvecs(rng, 9000)) + rng.choice([0.0, 1e-15, 1e-6, 0.3], (9000, 1, 1)) \
        * rng.normal(size=(9000, 3, 3))
    ortho, det = se3.rotation_defects(M)
    ref = np.linalg.norm(np.swapaxes(M, -1, -2) @ M - np.eye(3), axis=(-2, -1))
    assert np.allclose(ortho, ref, rtol=1e-12, atol=1e-15)
    assert np.allclose(det, np.linalg.det(M), rtol=1e-12, atol=1e-15)
    assert se3.rotation_defects(M.reshape(3, 3000, 3, 3))[0].shape == (3, 3000)


def test_projection_in_place_is_project_to_so3():
    rng = np.random.default_rng(2)
    R = se3.so3_exp(_rotvecs(rng, 500))
    M = R.copy()
    M[::7] += 1e-3 * rng.normal(size=M[::7].shape)      # drifted ones take the SVD
    M[3] = np.diag([1.0, 1.0, -1.0])                     # a reflection
    expected = se3.project_to_so3(M)
    for defects in (None, se3.rotation_defects(M)):
        out = np.zeros((500, 4, 4))
        out[:, :3, :3] = M
        se3.project_to_so3_in_place(out[:, :3, :3], defects)    # a view into poses
        _same(out[:, :3, :3], expected)
    untouched = np.setdiff1d(np.arange(500), np.r_[np.arange(0, 500, 7), 3])
    assert np.array_equal(expected[untouched], R[untouched])     # left as they are: copies


@steady
@given(arrays(np.float64, (64, 3), elements=st.floats(-ANGLE_LIMIT, ANGLE_LIMIT,
                                                       allow_nan=False)))
def test_rotations_from_rotation_vectors_are_rotations_to_rounding(w):
    ortho, det = se3.rotation_defects(se3.so3_exp(w))
    assert ortho.max() <= 1e-14 and det.min() > 0


@steady
@given(arrays(np.float64, (64, 4), elements=st.floats(-1, 1, allow_nan=False)),
       st.sampled_from(["xyz", "ZYX", "zxz", "XYX"]))
def test_rotations_from_quaternions_and_euler_angles_are_rotations_to_rounding(q, order):
    q = q[np.linalg.norm(q, axis=1) > 1e-3]
    if len(q):
        ortho, det = se3.rotation_defects(se3.so3_from_quat_xyzw(q))
        assert ortho.max() <= 1e-14 and det.min() > 0
    a = np.radians(q[:, :3] * ANGLE_LIMIT) if len(q) else np.zeros((1, 3))
    ortho, det = se3.rotation_defects(se3.so3_from_euler(order, a))
    assert ortho.max() <= 1e-14 and det.min() > 0
