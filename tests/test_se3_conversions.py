"""The quaternion and Euler conversions in pipeline.core.se3 (written in numpy so that reading a
pose file does not import scipy.spatial) agree with SciPy's Rotation, which the tests may import."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.core import se3

_quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 1e-3)


@settings(max_examples=200, deadline=None)
@given(_quats)
def test_quaternion_to_matrix_matches_scipy(q):
    assert np.allclose(se3.so3_from_quat_xyzw(np.array(q)), Rotation.from_quat(q).as_matrix(),
                       atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(_quats)
def test_matrix_to_quaternion_round_trips_with_positive_w(q):
    R = Rotation.from_quat(q).as_matrix()
    out = se3.quat_xyzw_from_so3(R)
    assert out[3] >= 0 and np.isclose(np.linalg.norm(out), 1.0)
    assert np.allclose(se3.so3_from_quat_xyzw(out), R, atol=1e-12)


def test_quaternion_extraction_is_stable_at_half_turns_and_identity():
    R = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])])
    q = se3.quat_xyzw_from_so3(R)
    assert np.allclose(np.abs(q), np.eye(4)[[3, 0, 1, 2]], atol=1e-15)


@pytest.mark.parametrize("order", ["xyz", "zyx", "xzx", "XYZ", "ZYX", "ZXZ"])
def test_euler_matches_scipy_both_extrinsic_and_intrinsic(order):
    a = np.random.default_rng(3).uniform(-np.pi, np.pi, (50, 3))
    assert np.allclose(se3.so3_from_euler(order, a), Rotation.from_euler(order, a).as_matrix(),
                       atol=1e-12)


def test_stacks_keep_their_shape():
    q = np.random.default_rng(1).normal(size=(2, 5, 4))
    assert se3.so3_from_quat_xyzw(q).shape == (2, 5, 3, 3)
    assert se3.quat_xyzw_from_so3(se3.so3_from_quat_xyzw(q)).shape == (2, 5, 4)


@settings(max_examples=200, deadline=None)
@given(_quats)
def test_rpy_matches_scipy_extrinsic_xyz(q):
    R = Rotation.from_quat(q).as_matrix()
    assert np.allclose(se3.so3_from_euler("xyz", se3.rpy_from_so3(R)), R, atol=1e-9)


def test_rpy_at_gimbal_lock_still_rebuilds_the_rotation():
    for pitch in (np.pi / 2, -np.pi / 2):
        R = se3.so3_from_euler("xyz", np.array([0.3, pitch, -0.7]))
        assert np.allclose(se3.so3_from_euler("xyz", se3.rpy_from_so3(R)), R, atol=1e-9)
