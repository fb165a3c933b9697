"""The tactile patch over the nipple's bump: :func:`surface.patch_lift` against a brute-force check.

Reference: an analytic skin (a paraboloid dome with a Gaussian nipple bump), meshed on a 1 mm
grid; the patch's box is filled with points and tested against the analytic height directly.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.planning import surface
from deepmp_edge.safety.scene import Scene

CENTRE, RADIUS, HEIGHT = np.array([0.5, -0.05]), 0.07, 0.05
BUMP_HEIGHT, BUMP_SIGMA = 0.005, 0.003


def _height(xy: np.ndarray, bump: bool) -> np.ndarray:
    r2 = ((xy - CENTRE) ** 2).sum(axis=-1)
    h = np.where(r2 < RADIUS**2, HEIGHT * (1 - r2 / RADIUS**2), 0.0)
    return h + (BUMP_HEIGHT * np.exp(-r2 / (2 * BUMP_SIGMA**2)) if bump else 0.0)


def _scene(bump: bool) -> Scene:
    g = np.arange(-RADIUS, RADIUS + 1e-9, 0.001)
    gx, gy = np.meshgrid(CENTRE[0] + g, CENTRE[1] + g, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    v = np.column_stack([xy, _height(xy, bump)])
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    f = np.vstack([np.column_stack([a, a + n, a + n + 1]), np.column_stack([a, a + n + 1, a + 1])])
    return Scene(0.0, v, f)


def _frame(tilt: float, towards: float) -> np.ndarray:
    """A contact frame whose z axis points into the skin, tilted ``tilt`` rad away from vertical
    with its tip leaning towards plan-view angle ``towards``."""
    z = np.array([np.sin(tilt) * np.cos(towards), np.sin(tilt) * np.sin(towards), -np.cos(tilt)])
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _deepest(point: np.ndarray, rot: np.ndarray, bump: bool, n: int = 21) -> float:
    """Brute force: how far the patch box at ``point`` reaches into the analytic skin along its
    axis (the largest move back that still leaves a box point below the skin), metres."""
    lo, hi = surface.patch_box()
    u = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    local = np.stack(np.meshgrid(*u, indexing="ij"), axis=-1).reshape(-1, 3)
    world = point + local @ rot.T
    moves = np.arange(0.0, 0.02, 0.0001)
    deepest = 0.0
    for m in moves:
        p = world - m * rot[:, 2]
        if np.any(_height(p[:, :2], bump) > p[:, 2]):
            deepest = m
    return deepest


def _contact(offset: float, press: float, bump: bool) -> np.ndarray:
    xy = CENTRE + np.array([offset, 0.0])
    return np.array([xy[0], xy[1], _height(xy[None], bump)[0] - press])


def test_a_smooth_dome_needs_no_lift():
    """Pressing 3 mm on the dome's top without a bump, the finger vertical: the patch is nowhere
    6 mm deep (its upslope edge 10 mm off the top is 2 mm higher at most)."""
    scene = _scene(bump=False)
    points = np.stack([_contact(d, 0.003, False) for d in (0.0, 0.01)])
    rots = np.stack([_frame(0.0, 0.0)] * 2)
    lift = surface.patch_lift(scene, points, rots, 0.006)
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
    lift = float(surface.patch_lift(scene, point[None], rot[None], 0.006)[0])
    assert lift > 0.0
    moved = point - lift * rot[:, 2]
    assert abs(_deepest(moved, rot, True) - 0.006) < 0.0004


def test_no_phantom_no_lift():
    scene = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    lift = surface.patch_lift(scene, np.array([[0.5, 0.0, 0.0]]), _frame(0.0, 0.0)[None], 0.006)
    np.testing.assert_array_equal(lift, 0.0)
