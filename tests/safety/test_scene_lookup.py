"""The scene's height lookups: the column-wise bilinear lookup is the 2-D grid's to the bit, and
the inside test of point sets is the depth's."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.safety import Scene
from deepmp_edge.safety.scene import RASTER_RES
from deepmp_edge.sim.dome import dome_mesh


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.01, v, f)


def _bilinear_reference(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the raster by (i, j) indexing, the table off the raster."""
    origin, heights = scene._raster
    out = np.full(len(xy), scene.table_height)
    for p, (x, y) in enumerate(xy):
        gx, gy = (x - origin[0]) / RASTER_RES, (y - origin[1]) / RASTER_RES
        i, j = int(np.floor(gx)), int(np.floor(gy))
        if 0 <= i < heights.shape[0] - 1 and 0 <= j < heights.shape[1] - 1:
            fx, fy = gx - i, gy - j
            out[p] = (heights[i, j] * (1 - fx) * (1 - fy) + heights[i + 1, j] * fx * (1 - fy)
                      + heights[i, j + 1] * (1 - fx) * fy + heights[i + 1, j + 1] * fx * fy)
    return out


def test_surface_height_is_the_grids_bilinear_interpolation(scene):
    lo, hi = scene.phantom_bounds
    xy = np.random.default_rng(0).uniform(lo[:2] - 0.03, hi[:2] + 0.03, (3000, 2))
    got = scene.surface_height(xy)
    np.testing.assert_array_equal(got, _bilinear_reference(scene, xy))
    assert (got > scene.table_height).mean() > 0.3 and (got == scene.table_height).any()


def test_any_inside_is_a_positive_depth_anywhere_in_the_set(scene):
    lo, hi = scene.phantom_bounds
    rng = np.random.default_rng(1)
    xy = rng.uniform(lo[:2] - 0.02, hi[:2] + 0.02, (1200, 2))
    z = scene.surface_height(xy) + rng.normal(0.003, 0.003, 1200)  # around the skin, mostly above it
    pts = np.column_stack([xy, z]).reshape(300, 4, 3)
    want = scene.depth(pts.reshape(-1, 3)).reshape(300, -1).max(axis=1) > 0
    np.testing.assert_array_equal(scene.any_inside(pts), want)
    assert 0.2 < want.mean() < 0.95  # both kinds of sets drawn
    one = pts[:, :1]  # single points: the depth's own sign
    np.testing.assert_array_equal(scene.any_inside(one), scene.depth(one.reshape(-1, 3)) > 0)
    table_only = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    np.testing.assert_array_equal(table_only.any_inside(np.array([[[0.0, 0.0, -0.001]], [[0.0, 0.0, 0.001]]])),
                                  [True, False])
