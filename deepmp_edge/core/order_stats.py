"""Medians, quantiles and sorted unique values that leave ``numpy.ma`` unimported.

NumPy 2's ``np.median``, ``np.percentile``, ``np.quantile`` and a plain ``np.unique`` each reach
``np.ma`` (``_median_nancheck``'s masked-array test, ``np.unique``'s ``is_masked`` fast-path test,
which the quantile's partition indices go through), and the first touch imports ``numpy.ma``: about
18-30 ms of every cold ``deepmp-edge plan`` (issue 12), for arrays that are never masked. These
functions do the same arithmetic as NumPy's (the same partition, the same ``mean`` of the middle
slice, the same linear interpolation ``_lerp`` of method 7 "linear", NaNs propagated the same
way), so the results are the same to the bit for plain ndarrays (tests/core/test_order_stats.py
holds them to NumPy's on random float32, float64 and integer arrays).
"""

from __future__ import annotations

import math

import numpy as np


def median(a: np.ndarray, axis: int | None = None) -> np.ndarray | np.floating:
    """``np.median(a, axis=axis)`` for a plain ndarray ``a``: a scalar for ``axis=None``, else the
    array of shape ``a.shape`` without ``axis``. A slice holding NaN gives NaN (as NumPy, without
    its RuntimeWarning)."""
    a = np.asanyarray(a)
    sz = a.size if axis is None else a.shape[axis]
    kth = [sz // 2 - 1, sz // 2] if sz % 2 == 0 else [(sz - 1) // 2]
    nans = np.issubdtype(a.dtype, np.inexact)
    if nans:
        kth.append(-1)
    part = np.partition(a, kth, axis=axis)  # axis=None: flattened
    ax = 0 if axis is None else axis
    index = part.shape[ax] // 2
    indexer = [slice(None)] * part.ndim
    indexer[ax] = slice(index, index + 1) if part.shape[ax] % 2 == 1 else slice(index - 1, index + 1)
    out = np.mean(part[tuple(indexer)], axis=ax)
    if nans and sz > 0:
        last = part.take(-1, axis=ax)
        bad = np.isnan(last)
        if bad.any():
            if isinstance(out, np.generic):
                return last
            np.copyto(out, last, where=bad)
    return out


def quantile(a: np.ndarray, q: float) -> np.floating:
    """``np.quantile(a, q)`` (method "linear", the whole array flattened, ``q`` a Python float in
    [0, 1]: NumPy's weak promotion, so float32 data interpolate in float32) as a NumPy scalar of
    ``a``'s float type (float64 for integers)."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile: expected q in [0, 1], got {q}")
    return _linear(np.asanyarray(a).ravel(), q)


def percentile(a: np.ndarray, q: float) -> np.floating:
    """``np.percentile(a, q)`` (method "linear", flattened, ``q`` a Python float in [0, 100])."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile: expected q in [0, 100], got {q}")
    return _linear(np.asanyarray(a).ravel(), q / 100)  # np.true_divide(q, 100): the same double


def _linear(arr: np.ndarray, q: float) -> np.floating:
    """NumPy's ``_quantile`` for one scalar ``q`` on the 1-D ``arr`` (n,): the virtual index
    (n - 1) q, its two neighbours from one partition, and ``_lerp`` between them."""
    n = arr.shape[0]
    if n == 0:
        raise IndexError("quantile of an empty array")
    vi = (n - 1) * q
    if vi >= n - 1:  # NumPy takes the largest value for both neighbours
        lo = hi = n - 1
    else:
        lo = math.floor(vi)
        hi = lo + 1
    part = np.partition(arr, sorted({0, n - 1, lo, hi}))
    if np.isnan(part[-1]):  # a NaN sorts last: NumPy returns it
        return part[-1]
    gamma = vi - (lo if vi < n - 1 else -1)  # NumPy's previous index is -1 above the bounds
    a, b = part[lo], part[hi]
    diff = b - a  # integers: the difference in the integer type, then float64, as NumPy
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma


def unique_sorted(a: np.ndarray) -> np.ndarray:
    """``np.unique(a)`` for an integer array: its distinct values, sorted, shape (U,)."""
    a = np.asanyarray(a)
    if a.dtype.kind not in "iub":
        raise TypeError(f"unique_sorted: expected an integer array, got {a.dtype}")
    s = np.sort(a, axis=None)
    if s.size == 0:
        return s
    keep = np.empty(s.shape, dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]
