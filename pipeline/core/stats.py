"""Order statistics with numpy's values, without numpy.ma: `median`, `nanmedian`, `quantile`,
`percentile`.

numpy's median and nanmedian (their NaN check) and its quantile and percentile (np.unique, inside
the linear interpolation) import numpy.ma on their first call: ~10 ms CPU of a fresh
`handeye calibrate`, paid for nothing.  These give the same values by a partition or a sort:
  - `median(x, axis=None)`: np.median(x, axis) (NaN where a reduced slice holds a NaN; the mean
    of the two middle values of an even count, computed as numpy does);
  - `nanmedian(x)`: np.nanmedian(x) of the flattened values;
  - `quantile(x, q, axis=None)` and `percentile(x, p, axis=None)`: numpy's default ("linear")
    method for one level q in [0, 1] (p in [0, 100]), with numpy's index and interpolation
    arithmetic, so the values agree to the last bit.
Empty input (and all-NaN for `nanmedian`) goes to numpy itself, which warns and returns NaN.
Medians over the float64 values: x is converted with np.asarray(x, dtype=float).

Pure core: no I/O.
"""

from __future__ import annotations

import numpy as np


def _sorted(x, axis):
    """(sorted float values, the axis they are sorted along); axis None flattens."""
    a = np.asarray(x, dtype=float)
    if axis is None:
        return np.sort(a, axis=None), 0
    return np.sort(a, axis=axis), axis


def median(x, axis: int | None = None):
    """np.median(x, axis): a float for axis None, else an array (see the module docstring).  By
    one partition, as numpy does (the last position included: NaN sorts there)."""
    a = np.asarray(x, dtype=float)
    ax = 0 if axis is None else axis
    if axis is None:
        a = a.ravel()
    n = a.shape[ax]
    if n == 0:
        return np.median(x, axis=axis)
    k = n // 2
    v = np.partition(a, (k, n - 1) if n % 2 else (k - 1, k, n - 1), axis=ax)
    if axis is None:
        if np.isnan(v[-1]):
            return float("nan")
        return float(v[k]) if n % 2 else float(0.5 * (v[k - 1] + v[k]))
    hi = np.take(v, k, axis=ax)
    m = hi if n % 2 else 0.5 * (np.take(v, k - 1, axis=ax) + hi)
    return np.where(np.isnan(np.take(v, n - 1, axis=ax)), np.nan, m)


def nanmedian(x) -> float:
    """np.nanmedian(x) of the flattened values: the median of those that are not NaN."""
    a = np.asarray(x, dtype=float).ravel()
    kept = a[~np.isnan(a)]
    if kept.size == 0:
        return float(np.nanmedian(x))
    return median(kept)


def quantile(x, q: float, axis: int | None = None):
    """np.quantile(x, q, axis) for one level q in [0, 1], numpy's default method: a float for
    axis None, else an array."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile level {q} outside [0, 1]")
    v, ax = _sorted(x, axis)
    n = v.shape[ax]
    if n == 0:
        return np.quantile(x, q, axis=axis)
    virtual = (n - 1) * q
    if virtual >= n - 1:              # numpy's index -1 (the last value) for both neighbours
        i = j = n - 1
        gamma = virtual + 1.0
    else:
        i = int(np.floor(virtual))
        j = i + 1
        gamma = virtual - i
    a, b = np.take(v, i, axis=ax), np.take(v, j, axis=ax)
    d = b - a
    out = b - d * (1.0 - gamma) if gamma >= 0.5 else a + d * gamma   # numpy's _lerp
    out = np.where(np.isnan(np.take(v, n - 1, axis=ax)), np.nan, out)
    return float(out) if axis is None else out


def percentile(x, p: float, axis: int | None = None):
    """np.percentile(x, p, axis) for one level p in [0, 100] (see `quantile`)."""
    return quantile(x, p / 100, axis=axis)
