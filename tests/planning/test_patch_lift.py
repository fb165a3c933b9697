"""The tactile patch over the nipple's bump: :func:`patch.patch_lift` against a brute-force check.

Reference: an analytic skin (a paraboloid dome with a Gaussian nipple bump; a steep plane), meshed
on a 1 mm grid (the plane on 3 mm, the scene's own raster: ``helpers.grid_scene``); the patch's
box is filled with points and tested against the analytic height directly.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import grid_scene, patch_deepest, tilted_frame

from deepmp_edge.planning import patch
from deepmp_edge.safety.scene import Scene

CENTRE, RADIUS, HEIGHT = np.array([0.5, -0.05]), 0.07, 0.05
BUMP_HEIGHT, BUMP_SIGMA = 0.005, 0.003


def _height(xy: np.ndarray, bump: bool) -> np.ndarray:
    r2 = ((xy - CENTRE) ** 2).sum(axis=-1)
    h = np.where(r2 < RADIUS**2, HEIGHT * (1 - r2 / RADIUS**2), 0.0)
    return h + (BUMP_HEIGHT * np.exp(-r2 / (2 * BUMP_SIGMA**2)) if bump else 0.0)


def _scene(bump: bool) -> Scene:
    return grid_scene(lambda xy: _height(xy, bump), CENTRE, RADIUS)


def _deepest(point: np.ndarray, rot: np.ndarray, bump: bool) -> float:
    return patch_deepest(point, rot, lambda xy: _height(xy, bump))


_frame = tilted_frame


def _contact(offset: float, press: float, bump: bool) -> np.ndarray:
    xy = CENTRE + np.array([offset, 0.0])
    return np.array([xy[0], xy[1], _height(xy[None], bump)[0] - press])


def test_a_smooth_dome_needs_no_lift():
    """Pressing 3 mm on the dome's top without a bump, the finger vertical: the patch is nowhere
    6 mm deep (its upslope edge 10 mm off the top is 2 mm higher at most)."""
    scene = _scene(bump=False)
    points = np.stack([_contact(d, 0.003, False) for d in (0.0, 0.01)])
    rots = np.stack([_frame(0.0, 0.0)] * 2)
    lift = patch.patch_lift(scene, points, rots, 0.006)
    np.testing.assert_array_equal(lift, 0.0)
    assert max(_deepest(p, r, False) for p, r in zip(points, rots)) < 0.006


@pytest.mark.parametrize("offset,tilt", [(0.006, 0.0), (0.008, 0.3), (0.01, 0.35)])
def test_the_patch_over_the_bump_is_eased_back_to_the_bound(offset, tilt):
    """Beside the bump the patch's edge would press it deeper than 6 mm; after the lift it
    presses exactly to the bound (brute force on the analytic skin, within the mesh's 1 mm grid)."""
    scene = _scene(bump=True)
    point = _contact(offset, 0.003, True)
    rot = _frame(tilt, 0.0)  # tip leaning outwards, off the dome's top, as along a wedge
    assert _deepest(point, rot, True) > 0.0065  # the fault: deeper than the bound without the lift
    lift = float(patch.patch_lift(scene, point[None], rot[None], 0.006)[0])
    assert lift > 0.0
    moved = point - lift * rot[:, 2]
    assert abs(_deepest(moved, rot, True) - 0.006) < 0.0004


def test_no_phantom_no_lift():
    scene = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    lift = patch.patch_lift(scene, np.array([[0.5, 0.0, 0.0]]), _frame(0.0, 0.0)[None], 0.006)
    np.testing.assert_array_equal(lift, 0.0)


SLOPE_CENTRE = np.array([0.5, 0.0])


def _slope(angle: float):
    """A plane rising towards -x at ``angle`` rad, 40 mm high at SLOPE_CENTRE."""
    return lambda xy: 0.04 - np.tan(angle) * (xy[..., 0] - SLOPE_CENTRE[0])


@pytest.mark.parametrize("slope,tilt", [(1.05, 0.7), (1.0, 0.6), (0.87, 0.45)])
def test_on_a_steep_slope_the_whole_face_is_eased_back(slope, tilt):
    """On the dome's steep outer slope (50-60 degrees) with the finger at or under its tilt cap
    (40 degrees), the skin rises into the patch at its uphill edge, between the vertices of a mesh
    on the scene's 3 mm raster: the lift must bound the whole face, not the vertices in it (the
    safety stage's box-against-mesh check found 8.1 mm where the vertices read 6.0 mm)."""
    height = _slope(slope)
    scene = grid_scene(height, SLOPE_CENTRE, 0.06, spacing=0.003)
    normal = np.array([np.sin(slope), 0.0, np.cos(slope)])
    point = np.array([*SLOPE_CENTRE, 0.04]) - 0.003 * normal  # pressed 3 mm along the normal
    rot = _frame(tilt, np.pi)  # the tip leaning uphill, towards the inward normal
    assert patch_deepest(point, rot, height) > 0.0065
    lift = float(patch.patch_lift(scene, point[None], rot[None], 0.006)[0])
    moved = point - lift * rot[:, 2]
    assert abs(patch_deepest(moved, rot, height) - 0.006) < 0.0004
    assert abs(float(patch.box_depth(scene, moved[None], rot[None])[0]) - 0.006) < 0.0004


@pytest.mark.parametrize("x", [-0.012, -0.006, 0.0, 0.004])
def test_a_face_over_a_cliff_reads_no_deeper_than_the_skin_reaches(x):
    """Where the finger's axis grazes a cliff of the mesh (a plateau's edge dropping 40 mm
    within 3 mm, as the phantom's foot meets the table), the box reads what the brute-force box
    reads (a lattice stepped along the axis read 20-80 mm over such cliffs on development
    wedges)."""
    def height(xy):
        return np.clip(0.04 * (1.0 - (xy[..., 0] - SLOPE_CENTRE[0]) / 0.003), 0.0, 0.04)

    scene = grid_scene(height, SLOPE_CENTRE, 0.06, spacing=0.003)
    rot = _frame(0.7, 0.0)  # tilted 40 degrees, its tip leaning off the plateau
    point = np.array([SLOPE_CENTRE[0] + x, SLOPE_CENTRE[1], 0.037])  # pressed 3 mm into the plateau
    depth = float(patch.box_depth(scene, point[None], rot[None])[0])
    assert abs(depth - patch_deepest(point, rot, height)) < 0.0005
