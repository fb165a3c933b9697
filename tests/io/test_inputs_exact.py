"""Issue 12: check_depth in place (the invalid pixels zeroed in its own copy, the valid share by a
count, the range from masked reductions) returns the previous array and raises the previous
messages, bit for bit and word for word."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.inputs import DEPTH_RANGE, MIN_VALID_FRACTION, check_depth

INTR = Intrinsics(fx=50.0, fy=50.0, cx=20.0, cy=15.0, width=40, height=30)


def _reference(depth, intr, name="depth"):
    """io/inputs.check_depth as it was."""
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        d = d.astype(np.float32) / 1000.0
    elif d.dtype.kind == "f":
        d = d.astype(np.float32)
    else:
        raise InputError(f"{name}: expected float metres or uint16 millimetres, got dtype {d.dtype}")
    if d.shape != (intr.height, intr.width):
        raise InputError(f"{name}: expected shape ({intr.height}, {intr.width}) like the image, got {d.shape}")
    d = np.where(np.isfinite(d), d, np.float32(0.0))
    if np.any(d < 0):
        raise InputError(f"{name}: contains negative depth values")
    valid = d > 0
    if valid.mean() < MIN_VALID_FRACTION:
        raise InputError(f"{name}: only {100 * valid.mean():.0f}% of pixels are valid (need {100 * MIN_VALID_FRACTION:.0f}%)")
    lo, hi = DEPTH_RANGE
    vals = d[valid]
    if vals.min() < lo or vals.max() > hi:
        raise InputError(f"{name}: valid depth must lie in [{lo}, {hi}] m, got [{vals.min():.3f}, {vals.max():.3f}]"
                         " (millimetres stored as float?)")
    return d


def _outcome(f, depth):
    try:
        return f(depth, INTR)
    except InputError as exc:
        return str(exc)


def test_check_depth_is_the_previous_check():
    rng = np.random.default_rng(0)
    cases = []
    for t in range(300):
        d = rng.uniform(0.05, 3.5, (30, 40)) if t % 3 else rng.uniform(0.3, 0.8, (30, 40))
        d[rng.random(d.shape) < rng.uniform(0, 0.9)] = 0.0
        if t % 5 == 0:
            d[rng.random(d.shape) < 0.05] = rng.choice([np.nan, np.inf, -np.inf])
        if t % 17 == 0:
            d[3, 4] = -0.01
        if t % 23 == 0:
            d[5, 5] = -0.0
        kind = t % 4
        if kind == 1:  # uint16 millimetres (no NaN there)
            d = np.round(np.nan_to_num(np.abs(d), posinf=0.0) * 1000).astype(np.uint16)
        cases.append(d.astype(np.float32) if kind == 0 else d)
    cases += [np.zeros((30, 40), np.float32), np.full((30, 40), np.nan), np.ones((29, 40)), np.ones((30, 40), np.int32)]
    seen = set()
    for d in cases:
        got, want = _outcome(check_depth, d.copy()), _outcome(_reference, d.copy())
        if isinstance(want, str):
            assert got == want
            seen.add(want.split(":")[1][:12])
        else:
            assert got.dtype == want.dtype and got.flags.c_contiguous
            assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
            seen.add("accepted")
    assert len(seen) >= 5  # accepted, and each refusal: negative, share, range, dtype/shape


def test_check_depth_leaves_the_callers_array_alone():
    d = np.full((30, 40), 0.5, np.float32)
    d[0, :] = np.nan
    keep = d.copy()
    check_depth(d, INTR)
    assert np.array_equal(d, keep, equal_nan=True)
