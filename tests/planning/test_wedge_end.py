"""Where a wedge ends: :func:`surface.wedge_end` on the measured skin, and the planner's wedge
goals against the simulator's true end rule (an independent reference: the analytic phantom)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.tasks import WPP_ANGLES, WPP_END_HEIGHT
from deepmp_edge.planning import surface
from deepmp_edge.planning.perception import OBJECT_HEIGHT
from deepmp_edge.planning.planner import Planner, wedge_goal
from deepmp_edge.safety.scene import Scene
from deepmp_edge.sim.demonstrations import wpp_end_radius
from deepmp_edge.sim.dome import DOME_CENTRE, DOME_HEIGHT, DOME_RADIUS, dome_mesh
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene


def _dome(drop=None) -> Scene:
    v, f = dome_mesh(rings=48, segments=96)
    if drop is not None:  # remove the triangles whose centroid satisfies ``drop``: a depth hole
        f = f[~drop(v[f].mean(axis=1))]
    return Scene(0.0, v, f)


def _radius_at(height: float) -> float:
    """Where the paraboloid dome is ``height`` high: z = H (1 - r^2 / R^2)."""
    return DOME_RADIUS * np.sqrt(1.0 - height / DOME_HEIGHT)


@pytest.mark.parametrize("angle", [0.0, 1.3, -2.2, 3.0])
def test_wedge_end_is_where_the_skin_is_the_end_height(angle):
    end = surface.wedge_end(_dome(), DOME_CENTRE, angle, WPP_END_HEIGHT)
    r = np.linalg.norm(end[:2] - DOME_CENTRE)
    assert abs(r - _radius_at(WPP_END_HEIGHT)) < 0.002  # 1 mm steps, 3 mm raster, a faceted mesh
    assert abs(end[2] - WPP_END_HEIGHT) < 0.002
    direction = (end[:2] - DOME_CENTRE) / r
    np.testing.assert_allclose(direction, [np.cos(angle), np.sin(angle)], atol=1e-9)


def test_a_small_depth_hole_on_the_slope_does_not_end_the_phantom():
    """A 5 mm gap in the mesh on the slope: the scene bridges it (safety.scene._bridge_holes), so
    the end is where the whole dome's is."""
    full = surface.wedge_end(_dome(), DOME_CENTRE, 0.0, WPP_END_HEIGHT)
    hole = _dome(lambda c: (np.abs(c[:, 1] - DOME_CENTRE[1]) < 0.006)
                 & (np.abs(c[:, 0] - DOME_CENTRE[0] - 0.025) < 0.0025))
    np.testing.assert_allclose(surface.wedge_end(hole, DOME_CENTRE, 0.0, WPP_END_HEIGHT), full, atol=0.0015)


def test_a_short_table_run_on_the_slope_does_not_end_the_phantom():
    """wedge_end's own rule: a run of table shorter than ``min_outside`` along the ray (a hole the
    scene did not bridge) is skipped; the end is read beyond it."""
    full = surface.wedge_end(_dome(), DOME_CENTRE, 0.0, WPP_END_HEIGHT)

    class Holed:  # the dome's scene with a 3 mm run of table across the ray at 25 mm
        table_height = 0.0
        _scene = _dome()

        def surface_height(self, xy):
            h = self._scene.surface_height(xy)
            d = np.asarray(xy)[:, 0] - DOME_CENTRE[0]
            return np.where((d > 0.0235) & (d < 0.0265), 0.0, h)

    np.testing.assert_allclose(surface.wedge_end(Holed(), DOME_CENTRE, 0.0, WPP_END_HEIGHT), full, atol=1e-12)


def test_a_wide_gap_ends_the_phantom_and_the_inset_keeps_the_end_inside_it():
    gap = _dome(lambda c: np.abs(c[:, 0] - DOME_CENTRE[0] - 0.03) < 0.006)  # a 12 mm trench across the dome
    end = surface.wedge_end(gap, DOME_CENTRE, 0.0, WPP_END_HEIGHT, inset=0.01)
    assert end[0] - DOME_CENTRE[0] <= 0.024 - 0.01 + 0.003  # 10 mm inside the trench (3 mm raster)


def test_no_skin_that_high_gives_none():
    assert surface.wedge_end(_dome(), DOME_CENTRE, 0.0, DOME_HEIGHT + 0.01) is None


@pytest.fixture(scope="module")
def planner():
    return Planner(threads=1)


@pytest.mark.parametrize("seed, x, y, yaw", [(3, 0.47, -0.10, 0.4), (8, 0.52, -0.05, -0.9)])
def test_planner_wedge_goals_follow_the_true_end_rule(planner, seed, x, y, yaw):
    """On a rendered frame (camera noise, the dome seen from 0.55 m), each of the seven goals lies
    where the TRUE skin along its own direction ends by the dataset's rule, within 3 mm radially:
    the height is read at the goal's base-frame x, y (reading the pixel that sees the table point
    below it put goals up to ~10 mm off on the slope, in or out depending on the side)."""
    ph = Phantom(x, y, yaw)
    rgb, depth = render_scene(ph, np.random.default_rng(seed))
    perception = planner.perceive(planner.frame(rgb, depth, "rtp"), "rtp")
    for path in range(1, len(WPP_ANGLES) + 1):
        goal, pixel = wedge_goal(perception, path)
        theta = np.arctan2(goal[1] - ph.nipple[1], goal[0] - ph.nipple[0])
        rho = np.linalg.norm(goal[:2] - ph.nipple[:2])
        assert abs(rho - wpp_end_radius(ph, theta)) < 0.003, (path, rho, wpp_end_radius(ph, theta))
        assert np.all((pixel >= 0) & (pixel < 256))
