"""The contact rules' fused height lookup (safety.contact_rules._surface_and_cells) is
Scene.surface_height to the bit, and its slope-raster cell is the floor index the contact rules
computed before, on random points over, beside and far off the raster (cell edges included)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.safety import Scene
from deepmp_edge.safety.contact_rules import _slope_bounds, _surface_and_cells
from deepmp_edge.safety.scene import RASTER_RES
from deepmp_edge.sim.dome import dome_mesh


def _scenes():
    v, f = dome_mesh()
    yield Scene(0.0, v, f)
    rng = np.random.default_rng(11)  # a small bumpy patch above a raised table
    g = np.stack(np.meshgrid(np.linspace(0.3, 0.34, 6), np.linspace(-0.02, 0.01, 5), indexing="ij"), -1).reshape(-1, 2)
    z = 0.05 + rng.uniform(0.0, 0.02, len(g))
    faces = [(i * 5 + j, i * 5 + j + 1, (i + 1) * 5 + j) for i in range(5) for j in range(4)]
    faces += [(i * 5 + j + 1, (i + 1) * 5 + j + 1, (i + 1) * 5 + j) for i in range(5) for j in range(4)]
    yield Scene(0.04, np.column_stack([g, z]), np.array(faces))


def _points(scene: Scene, rng: np.random.Generator, n: int) -> np.ndarray:
    origin, heights = scene._raster
    span = np.array(heights.shape) * RASTER_RES
    xy = origin + rng.uniform(-0.3, 1.3, (n, 2)) * span  # over, beside and off the raster
    edges = origin + rng.integers(-3, np.array(heights.shape) + 3, (n // 4, 2)) * RASTER_RES  # on cell edges
    far = rng.normal(0.0, 5.0, (n // 8, 2))
    return np.concatenate([xy, edges, far, -edges])


@pytest.mark.parametrize("scene", list(_scenes()), ids=["dome", "patch"])
def test_fused_lookup_is_surface_height_to_the_bit(scene):
    rng = np.random.default_rng(5)
    origin, factor, upper, pad = _slope_bounds(scene)
    for _ in range(5):
        xy = _points(scene, rng, 4000)
        h, cells = _surface_and_cells(scene, xy[:, 0].copy(), xy[:, 1].copy(), pad, factor.shape)
        np.testing.assert_array_equal(h, scene.surface_height(xy))
        assert np.array_equal(_surface_and_cells(scene, xy[:, 0], xy[:, 1])[0], h)
        idx = np.floor((xy - origin) / RASTER_RES).astype(np.int64) + pad  # the previous slope index
        idx = np.minimum(np.maximum(idx, 0), np.array(factor.shape) - 1)
        np.testing.assert_array_equal(cells, idx[:, 0] * factor.shape[1] + idx[:, 1])
        inside = (h != scene.table_height)
        assert inside.mean() > 0.1 and (~inside).mean() > 0.1  # both kinds of point occur


def test_no_phantom_reads_the_table():
    scene = Scene(0.02, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    x = np.array([0.1, -3.0, 7.5])
    h, cells = _surface_and_cells(scene, x, x, 3, (4, 4))
    np.testing.assert_array_equal(h, scene.surface_height(np.column_stack([x, x])))
    assert cells.shape == (3,)
