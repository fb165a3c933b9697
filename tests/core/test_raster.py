"""core.raster: the median-filter masks and windows equal OpenCV's whole-frame filters (issue 12)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepmp_edge.core.raster import largest_region, median_above, median_window


def _field(rng: np.random.Generator, shape=(61, 83)) -> np.ndarray:
    """Heights with blobs, plateaus exactly at the level (ties), NaN-free float32."""
    x = rng.normal(0.0, 0.006, shape)
    for _ in range(4):
        cy, cx, r = rng.integers(0, shape[0]), rng.integers(0, shape[1]), rng.uniform(3, 15)
        yy, xx = np.mgrid[: shape[0], : shape[1]]
        x += 0.04 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / r**2)
    x[rng.random(shape) < 0.1] = 0.008  # exactly the level
    x[:, :3] = 0.05  # an object touching the border
    return x.astype(np.float32)


@pytest.mark.parametrize("ksize", [3, 5])
def test_median_above_is_the_median_filter_mask(ksize):
    rng = np.random.default_rng(ksize)
    for _ in range(20):
        x = _field(rng)
        for level in (0.008, 0.004, 0.02):
            want = cv2.medianBlur(x, ksize) > level
            assert np.array_equal(median_above(x, level, ksize), want)


@pytest.mark.parametrize("ksize", [3, 5])
def test_median_window_equals_the_whole_frame_filter(ksize):
    rng = np.random.default_rng(10 + ksize)
    x = _field(rng)
    full = cv2.medianBlur(x, ksize)
    boxes = [(0, 61, 0, 83), (0, 5, 0, 7), (56, 61, 70, 83), (10, 30, 20, 50), (1, 2, 1, 2)]
    for y0, y1, x0, x1 in boxes:
        assert np.array_equal(median_window(x, ksize, (y0, y1, x0, x1)), full[y0:y1, x0:x1])


def test_largest_region_is_the_largest_component():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = cv2.medianBlur(_field(rng), 3) > 0.01
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
        got = largest_region(m)
        if n <= 1:
            assert got is None
            continue
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        crop, (y0, y1, x0, x1) = got
        full = np.zeros_like(m)
        full[y0:y1, x0:x1] = crop
        assert np.array_equal(full, labels == k)
        assert crop.sum() == stats[k, cv2.CC_STAT_AREA]
    assert largest_region(np.zeros((5, 5), bool)) is None
