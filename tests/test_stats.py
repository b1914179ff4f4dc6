"""pipeline/core/stats.py gives numpy's order statistics (to the last bit) without importing numpy.ma."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.core import stats

ROOT = Path(__file__).resolve().parents[1]

finite = st.floats(-1e6, 1e6, allow_nan=False)
values = st.lists(st.one_of(finite, st.just(float("nan"))) | finite, min_size=1, max_size=40)


def same(got, want):
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0.0, equal_nan=True)


@settings(max_examples=200, deadline=None)
@given(values)
def test_median_and_nanmedian_are_numpys(x):
    same(stats.median(x), np.median(x))
    if not np.isnan(x).all():
        same(stats.nanmedian(x), np.nanmedian(x))


@settings(max_examples=200, deadline=None)
@given(values, st.floats(0.0, 1.0))
def test_quantile_and_percentile_are_numpys(x, q):
    same(stats.quantile(x, q), np.quantile(x, q))
    same(stats.percentile(x, 100 * q), np.percentile(x, 100 * q))


@pytest.mark.parametrize("q", [0.0, 0.2, 0.5, 0.9, 0.95, 1.0])
def test_along_an_axis(q):
    rng = np.random.default_rng(3)
    for shape in ((5, 7), (6, 8), (4, 1)):
        V = rng.normal(size=shape)
        V[0, 0] = np.nan
        for axis in (0, 1):
            same(stats.median(V, axis=axis), np.median(V, axis=axis))
            same(stats.quantile(V, q, axis=axis), np.quantile(V, q, axis=axis))
            same(stats.percentile(V, 100 * q, axis=axis), np.percentile(V, 100 * q, axis=axis))


def test_scalars_back_for_flat_input_and_numpy_for_empty():
    assert isinstance(stats.median([3.0, 1.0, 2.0, 10.0]), float)
    assert stats.median(np.array([[3.0, 1.0], [2.0, 10.0]])) == pytest.approx(2.5)
    assert stats.quantile([1.0, 2.0, 3.0], 0.25) == pytest.approx(1.5)
    with pytest.warns(RuntimeWarning):
        assert np.isnan(stats.median([]))
    with pytest.raises(ValueError):
        stats.quantile([1.0], 1.5)


def test_no_numpy_ma_import():
    code = ("import sys\nfrom pipeline.core import stats\nx = [3.0, float('nan'), 1.0, 2.0]\n"
            "stats.median(x); stats.nanmedian(x); stats.quantile(x, 0.3); stats.percentile(x, 90)\n"
            "stats.median([[1.0, 2.0], [3.0, 4.0]], axis=1)\n"
            "print('numpy.ma' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.stdout.strip() == "False", p.stderr
