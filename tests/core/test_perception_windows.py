"""Issue 12: the perception checks computed on the object's window and on the invalid pixels only
give the whole-frame values (hole filling, the consistency check's blur, heights and points)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics, depth_to_points, transform_points
from deepmp_edge.planning import consistency as cons
from deepmp_edge.planning import perception as perc
from deepmp_edge.core.raster import fill_holes_dense
from deepmp_edge.safety.scene import fill_holes


def _depth_with_holes(rng: np.random.Generator, shape=(48, 64)) -> np.ndarray:
    d = rng.uniform(0.3, 0.6, shape).astype(np.float32)
    d[rng.random(shape) < rng.uniform(0.0, 0.95)] = 0
    if rng.random() < 0.3:
        d[:, : int(rng.integers(1, 20))] = 0  # a wide hole at the border
    return d


def test_fill_holes_visits_holes_as_the_dense_erosion_does():
    rng = np.random.default_rng(0)
    for t in range(60):
        d = _depth_with_holes(rng)
        r = int(rng.integers(1, 30))
        want = fill_holes_dense(d.copy(), r)
        assert np.array_equal(fill_holes(d, r), want), t
    # no holes, all holes, non-finite values (the dense path)
    d = rng.uniform(0.3, 0.6, (10, 12)).astype(np.float32)
    assert np.array_equal(fill_holes(d), d)
    assert np.array_equal(fill_holes(np.zeros((6, 7), np.float32)), np.zeros((6, 7), np.float32))
    d[2, 3], d[5, 5] = np.nan, 0
    assert np.array_equal(fill_holes(d), fill_holes_dense(d.copy(), 24), equal_nan=True)


@pytest.mark.parametrize("sigma", [5.0, 15.0])
def test_blur_window_equals_the_whole_frame_blur(sigma):
    """Bit for bit, on windows anywhere (the corners included) of frames of even and odd widths."""
    rng = np.random.default_rng(int(sigma))
    for shape in [(240, 320), (101, 203)]:
        g = rng.uniform(0, 255, shape).astype(np.float32)
        full = cv2.GaussianBlur(g, (0, 0), sigma)
        wins = [(0, shape[0], 0, shape[1]), (0, 40, 0, 50), (shape[0] - 40, shape[0], shape[1] - 40, shape[1])]
        for _ in range(25):
            y0, x0 = int(rng.integers(0, shape[0] - 1)), int(rng.integers(0, shape[1] - 1))
            wins.append((y0, int(rng.integers(y0 + 1, shape[0] + 1)), x0, int(rng.integers(x0 + 1, shape[1] + 1))))
        for win in wins:
            assert np.array_equal(cons._blur_window(g, win, sigma), full[win[0]:win[1], win[2]:win[3]]), win


@pytest.fixture(scope="module")
def frame():
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rgb, depth = render_scene(Phantom(0.43, -0.02, 0.4), np.random.default_rng(5))
    return rgb, depth, camera_extrinsics()


def test_heights_and_points_match_the_point_cloud(frame):
    _, depth, ext = frame
    pts, uv = depth_to_points(depth, D435I, stride=2)
    base = transform_points(ext, pts)
    h = perc.height_map(depth, D435I, ext, stride=2)
    assert np.allclose(h[uv[:, 1] // 2, uv[:, 0] // 2], base[:, 2], rtol=0, atol=1e-12)
    assert np.isnan(h[depth[::2, ::2] <= 0]).all()
    grid = perc._box_points(depth, D435I, ext, (0, D435I.height, 0, D435I.width))
    full = transform_points(ext, depth_to_points(depth, D435I)[0])
    assert np.allclose(grid[depth > 0], full, rtol=0, atol=1e-12)


def test_dome_window_equals_the_whole_frame_dome(frame):
    """The windowed dome (mask, apex, range, above-apex mask) is the whole-frame one cut to its window."""
    rgb, depth, ext = frame
    cfg = cons.ConsistencyConfig()
    full_mask, apex, rng, above = cons._dome(depth, D435I, ext, 0.0, cfg.apex_band)
    for margin in (0, 32, 400):
        mask, apex_w, rng_w, above_w, (y0, y1, x0, x1) = cons._dome_window(depth, D435I, ext, 0.0, cfg.apex_band, margin)
        assert np.array_equal(mask, full_mask[y0:y1, x0:x1]) and mask.sum() == full_mask.sum()
        assert np.array_equal(above_w, above[y0:y1, x0:x1])
        assert np.array_equal(apex_w, apex) and rng_w == rng
    heights = perc.depth_heights(depth, D435I, ext)
    assert np.array_equal(cons._dome_window(depth, D435I, ext, 0.0, cfg.apex_band, 32, heights)[0],
                          cons._dome_window(depth, D435I, ext, 0.0, cfg.apex_band, 32)[0])
    with pytest.raises(ValueError, match="heights"):
        cons.check_frame_consistency(rgb, depth, D435I, ext, table_height=0.01, heights=heights)


def test_shared_heights_give_the_same_measurements(frame):
    """Each check with the frame's DepthHeights passed in measures what it measures alone."""
    rgb, depth, ext = frame
    heights = perc.depth_heights(depth, D435I, ext)
    assert perc.check_phantom(depth, D435I, ext, heights=heights) == perc.check_phantom(depth, D435I, ext)
    a, b = perc.detect_nipple(rgb, depth, D435I, ext, heights=heights), perc.detect_nipple(rgb, depth, D435I, ext)
    assert np.array_equal(a.pixel, b.pixel) and np.array_equal(a.position, b.position)
    assert perc.estimate_yaw(depth, D435I, ext, heights=heights) == perc.estimate_yaw(depth, D435I, ext)
    c, d = cons.check_frame_consistency(rgb, depth, D435I, ext, heights=heights), cons.check_frame_consistency(rgb, depth, D435I, ext)
    assert all(np.array_equal(getattr(c, f), getattr(d, f)) for f in c.__dataclass_fields__)
    assert np.array_equal(perc.height_map(depth, D435I, ext, stride=2), heights.heights[::2, ::2], equal_nan=True)
