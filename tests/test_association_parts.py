"""The shared and batched parts the association stage computes once: each must give what the
direct computation gives (the stage's decisions and figures rest on them)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.associate import dedup, pair_check
from pipeline.core import se3
from pipeline.poses.readers import read_poses, read_rotation_forms


def _poses(n, rng, spread=0.8):
    return se3.make_T(se3.so3_exp(rng.normal(size=(n, 3)) * spread), rng.normal(size=(n, 3)) * 0.3)


def test_rotation_angle_is_the_angle_of_the_log_near_zero_and_pi():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang = np.concatenate([rng.uniform(0, np.pi, 100), rng.uniform(0, 1e-4, 100),
                          np.pi - rng.uniform(0, 1e-3, 100)])
    R = se3.so3_exp(axes * ang[:, None])
    got = se3.rotation_angle_rad(R)
    np.testing.assert_allclose(got, np.linalg.norm(se3.so3_log(R), axis=-1), rtol=1e-12,
                               atol=1e-15)
    np.testing.assert_allclose(got, ang, atol=1e-9)
    assert float(se3.rotation_angle_rad(np.eye(3))) == 0.0


def _naive_quantile(values, pairs, n, among, q):
    out = np.full(n, np.nan)
    for s in range(n):
        v = [values[k] for k, (i, j) in enumerate(pairs) if s in (i, j)
             and (among is None or among[j if i == s else i]) and np.isfinite(values[k])]
        if v:
            out[s] = np.percentile(v, q)
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(3, 12), st.integers(0, 10_000), st.sampled_from([30.0, 50.0, 100.0]),
       st.booleans(), st.booleans())
def test_per_sample_quantile_is_numpys_percentile_per_sample(n, seed, q, with_among, lopsided):
    rng = np.random.default_rng(seed)
    if lopsided:     # one sample in every pair: the layout falls back to one sort of all motions
        pairs = np.stack([np.zeros(n - 1, int), np.arange(1, n)], axis=1)
        pairs = np.concatenate([pairs] * 200)
    else:
        i, j = np.triu_indices(n, 1)
        pairs = np.stack([i, j], axis=1)
    values = rng.normal(size=len(pairs))
    values[rng.random(len(pairs)) < 0.2] = np.nan
    among = rng.random(n) < 0.6 if with_among else None
    got = pair_check.per_sample_quantile(values, pairs, n, among=among, q=q)
    np.testing.assert_allclose(got, _naive_quantile(values, pairs, n, among, q), rtol=1e-12,
                               atol=1e-12, equal_nan=True)


def test_batched_quantiles_and_robust_cores_are_those_of_each_row():
    rng = np.random.default_rng(3)
    n = 15
    i, j = np.triu_indices(n, 1)
    pairs = np.stack([i, j], axis=1)
    slots = pair_check._Slots(pairs, n)
    d_ang = np.abs(rng.normal(size=(6, len(pairs)))) * 1e-3
    d_ang[2, pairs[:, 0] == 4] += 0.5          # one sample mispaired in row 2
    d_ang[5] = np.abs(rng.normal(size=len(pairs)))   # a random pairing
    d_pitch = np.abs(rng.normal(size=d_ang.shape)) * 1e-4
    d_pitch[rng.random(d_pitch.shape) < 0.3] = np.nan
    among = rng.random((6, n)) < 0.7
    batched = slots.quantile(d_ang, among=among)
    for k in range(6):
        np.testing.assert_allclose(batched[k], slots.quantile(d_ang[k], among=among[k]), rtol=1e-12,
                                   atol=0.0, equal_nan=True)
    cores = pair_check._robust_cores(d_ang, d_pitch, pairs, n, pair_check.SUSPECT_Z)
    assert not cores[2].core[4] and cores[0].core.all()
    for k, c in enumerate(cores):
        alone = pair_check._robust_cores(d_ang[k:k + 1], d_pitch[k:k + 1], pairs, n,
                                         pair_check.SUSPECT_Z)[0]
        np.testing.assert_array_equal(c.core, alone.core)
        np.testing.assert_allclose(c.z, alone.z, rtol=1e-12, atol=1e-15, equal_nan=True)
        assert c.angle_stat == pytest.approx(alone.angle_stat, rel=1e-12, nan_ok=True)
        assert c.scale_pitch == pytest.approx(alone.scale_pitch, rel=1e-12, nan_ok=True)


def test_invariant_tables_give_the_invariants_of_any_pairing():
    rng = np.random.default_rng(5)
    Tr, Tc = _poses(12, rng), _poses(12, rng)
    i, j = np.triu_indices(12, 1)
    pairs = np.stack([i, j], axis=1)
    table, direct = pair_check._Invariants(Tr, Tc, 10_000), pair_check._Invariants(Tr, Tc, 0)
    assert table.table is not None and direct.table is None
    perm = rng.permutation(12)       # reverses some pairs: a motion's inverse, same invariants
    for a, b in ((table.robot(pairs), direct.robot(pairs)),
                 (table.camera(pairs, perm), direct.camera(pairs, perm))):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-9, atol=1e-12)


def _near_identical_every_kept_pose(T, min_rot_deg, min_trans_m):
    """near_identical_poses' rule as stated: each pose against every pose kept before it."""
    keep, kept = np.ones(len(T), bool), []
    for i in range(len(T)):
        rot, trans = dedup._distances_to(T[kept], T[i]) if kept else (np.zeros(0), np.zeros(0))
        close = (rot < min_rot_deg) & (trans < min_trans_m)
        if close.any():
            keep[i] = False
            continue
        kept.append(i)
    return keep


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300),
       min_trans_m=st.sampled_from([0.0, 1e-4, 0.002, 0.01, np.inf]))
def test_near_identical_poses_looked_up_by_cell_as_against_every_kept_pose(seed, n, min_trans_m):
    # A slow stream (steps of a fraction of the thresholds) that comes back to where it was.
    rng = np.random.default_rng(seed)
    w = np.cumsum(rng.normal(size=(n, 3)) * 0.004, axis=0)
    p = np.cumsum(rng.normal(size=(n, 3)) * 6e-4, axis=0)
    p[n // 2:] = p[: n - n // 2] + rng.normal(size=(n - n // 2, 3)) * 5e-4
    T = se3.make_T(se3.so3_exp(w), p)
    keep, reasons = dedup.near_identical_poses(T, 0.5, min_trans_m)
    np.testing.assert_array_equal(keep, _near_identical_every_kept_pose(T, 0.5, min_trans_m))
    assert all((r is None) == k for r, k in zip(reasons, keep))


def test_near_identical_poses_name_the_closest_kept_pose():
    T = se3.make_T(se3.so3_exp(np.radians([[0, 0, 0], [0, 0, 0.3], [0, 0, 0.1]])), np.zeros((3, 3)))
    keep, reasons = dedup.near_identical_poses(T, 1.0, 0.002, names=["a", "b", "c"])
    assert keep.tolist() == [True, False, False]
    assert "from kept 'a'" in str(reasons[2]) and "0.100 deg" in str(reasons[2])


def test_rotation_forms_from_one_parse_are_what_read_poses_gives(tmp_path):
    rng = np.random.default_rng(7)
    rows = np.column_stack([rng.normal(size=(8, 3)), rng.uniform(-1.5, 1.5, (8, 3))])
    path = tmp_path / "robot.csv"
    np.savetxt(path, rows, delimiter=",", header="x,y,z,rx,ry,rz", comments="", fmt="%.9f")
    forms = ["rotvec", "euler-xyz-rad", "euler-ZYX-deg", "quat-xyzw", "matrix", "bogus"]
    got = read_rotation_forms(path, "robot", forms, units="mm")
    assert list(got) == ["rotvec", "euler-xyz-rad", "euler-ZYX-deg"]   # the others refused
    for form, T in got.items():
        want = read_poses(path, "robot", units="mm", rotation=form, inverted=False).T_base_tcp
        np.testing.assert_allclose(T, want, rtol=1e-14, atol=1e-15)
    assert read_rotation_forms(tmp_path / "missing.csv", "robot", ["rotvec"]) == {}


@pytest.mark.parametrize("n", [3, 7, 40])
def test_gross_outlier_scores_unchanged_by_the_angle_only_path(n):
    from pipeline.associate.outliers import _angle_scores

    rng = np.random.default_rng(n)
    P, C = _poses(n, rng), _poses(n, rng)
    ok = np.ones(n, bool)
    idx = np.flatnonzero(ok)
    i, j = np.tril_indices(len(idx), -1)
    pairs = np.stack([i, j], axis=1)
    A = se3.inv(P[pairs[:, 1]]) @ P[pairs[:, 0]]
    B = C[pairs[:, 1]] @ se3.inv(C[pairs[:, 0]])
    diff = np.degrees(np.abs(np.linalg.norm(se3.so3_log(A[:, :3, :3]), axis=1)
                             - np.linalg.norm(se3.so3_log(B[:, :3, :3]), axis=1)))
    want = _naive_quantile(diff, pairs, n, None, 50.0)
    np.testing.assert_allclose(_angle_scores(P, C, ok), want, rtol=1e-9, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="ab./\\ XY_0", max_size=14))
def test_name_key_is_the_case_folded_path_stem(name):
    from pathlib import Path

    from pipeline.associate.pairing import name_key

    assert name_key(name) == Path(name.replace("\\", "/")).stem.strip().lower()


@pytest.mark.parametrize("n", [3, 65, 66, 300])
def test_outlier_partner_draws_as_drawn_from_the_others_themselves(n):
    from pipeline.associate.outliers import MAX_PARTNERS, _partner_pairs

    if n - 1 <= MAX_PARTNERS:
        i, j = np.tril_indices(n, -1)
        want = np.stack([i, j], axis=1)
    else:
        rng = np.random.default_rng(0)
        others = np.array([rng.choice(np.delete(np.arange(n), i), MAX_PARTNERS, replace=False)
                           for i in range(n)])
        i = np.repeat(np.arange(n), MAX_PARTNERS)
        j = others.reshape(-1)
        want = np.unique(np.stack([np.maximum(i, j), np.minimum(i, j)], axis=1), axis=0)
    np.testing.assert_array_equal(_partner_pairs(n), want)
