"""The scene's height field bridges small gaps in a depth mesh and keeps its outline
(:func:`deepmp_edge.safety.scene._bridge_holes`), against the analytic dome."""

from __future__ import annotations

import numpy as np

from deepmp_edge.safety.scene import RASTER_RES, Scene
from deepmp_edge.sim.dome import DOME_CENTRE, DOME_RADIUS, dome_height, dome_mesh


def _dome(drop=None) -> Scene:
    v, f = dome_mesh(rings=48, segments=96)
    if drop is not None:  # remove the triangles whose centroid satisfies ``drop``
        f = f[~drop(v[f].mean(axis=1))]
    return Scene(0.0, v, f)


def _near(c, dx, dy, half_x, half_y):
    return (np.abs(c[:, 0] - DOME_CENTRE[0] - dx) < half_x) & (np.abs(c[:, 1] - DOME_CENTRE[1] - dy) < half_y)


def test_a_small_gap_on_the_slope_reads_as_skin():
    """A 5 x 8 mm gap (triangles dropped) on the slope: without the bridge the height field read
    table there; with it, the skin within 2 mm of the true dome (a 3 mm raster on a 40 deg slope)."""
    scene = _dome(lambda c: _near(c, 0.035, 0.0, 0.0025, 0.004))
    g = np.linspace(-0.002, 0.002, 5)
    xy = DOME_CENTRE + np.array([0.035, 0.0]) + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    h = scene.surface_height(xy)
    assert np.all(h > 0.02)  # not the table
    np.testing.assert_allclose(h, dome_height(xy), atol=0.002)


def test_a_wide_gap_stays_a_gap():
    """A 12 mm trench (4 raster cells) is not bridged: the scene does not invent skin it did not see."""
    scene = _dome(lambda c: _near(c, 0.03, 0.0, 0.006, 0.1))
    xy = DOME_CENTRE + np.array([[0.03, 0.0], [0.03, 0.02], [0.03, -0.02]])
    np.testing.assert_array_equal(scene.surface_height(xy), 0.0)


def test_the_outline_is_kept():
    """Outside the dome's footprint the height field stays the table (a closing does not grow a
    convex outline), and the full dome is unchanged."""
    scene = _dome()
    a = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    out = DOME_CENTRE + (DOME_RADIUS + 2 * RASTER_RES) * np.column_stack([np.cos(a), np.sin(a)])
    np.testing.assert_array_equal(scene.surface_height(out), 0.0)
    inside = DOME_CENTRE + 0.5 * DOME_RADIUS * np.column_stack([np.cos(a), np.sin(a)])
    np.testing.assert_allclose(scene.surface_height(inside), dome_height(inside), atol=0.0015)
