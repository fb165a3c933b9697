"""core/order_stats: NumPy's median, quantile, percentile and unique to the bit, without numpy.ma."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from deepmp_edge.core import order_stats


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64, np.int32])
def test_quantiles_and_medians_equal_numpys_to_the_bit(dtype):
    rng = np.random.default_rng(20261217)
    for n in [*range(1, 12), *rng.integers(12, 2000, 60)]:
        if np.dtype(dtype).kind == "f":
            x = (rng.normal(size=n) * 10.0 ** rng.uniform(-4, 3)).astype(dtype)
            x[rng.integers(0, n, max(n // 5, 1))] = x[0]  # ties
        else:
            x = rng.integers(-1000, 1000, n).astype(dtype)
        for q in (0.0, 0.05, 0.5, 0.99, 0.995, 1.0, float(rng.uniform())):
            assert _same(order_stats.quantile(x, q), np.quantile(x, q)), (n, q)
            assert _same(order_stats.percentile(x, 100 * q), np.percentile(x, 100 * q)), (n, q)
        assert _same(order_stats.median(x), np.median(x)), n
        if n >= 6:
            m = x[: n // 3 * 3].reshape(-1, 3)
            for axis in (0, 1):
                assert _same(order_stats.median(m, axis=axis), np.median(m, axis=axis)), (n, axis)


def test_nan_propagates_as_in_numpy():
    x = np.random.default_rng(3).normal(size=(41, 3))
    x[7, 1] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert _same(order_stats.median(x), np.median(x))
        assert _same(order_stats.median(x, axis=0), np.median(x, axis=0))
        assert _same(order_stats.quantile(x, 0.3), np.quantile(x, 0.3))
        assert _same(order_stats.percentile(x, 99.5), np.percentile(x, 99.5))


def test_unique_sorted_equals_numpys_unique():
    rng = np.random.default_rng(4)
    for n in (0, 1, 2, 17, 500):
        x = rng.integers(-50, 50, n)
        assert _same(order_stats.unique_sorted(x), np.unique(x))
        assert _same(order_stats.unique_sorted(x.astype(np.int32).reshape(-1, 1)), np.unique(x.astype(np.int32)))
    with pytest.raises(TypeError):
        order_stats.unique_sorted(np.ones(3))


def test_a_reach_and_a_wedge_leave_numpy_ma_unimported():
    """numpy.ma (18-30 ms of a cold plan) is imported by np.median/percentile/quantile/unique;
    planning a reach and a wedge on the bench frame uses none of them."""
    code = ("import sys\n"
            "from deepmp_edge.bench.plan_latency import demo_frame\n"
            "from deepmp_edge import Planner\n"
            "rgb, depth = demo_frame()\n"
            "planner = Planner(threads=1)\n"
            "planner.plan(rgb, depth, 'rtp'); planner.plan(rgb, depth, 'wpp', path=2)\n"
            "print('numpy.ma' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
