"""The hand's roll about the finger on the dome's steep outer slope (:func:`patch.tool_roll`).

A wedge from the top of an analytic paraboloid dome (50 mm high, 70 mm radius) outwards to
where its slope is 52 degrees, the finger capped at 40 degrees of tilt and the hand held level
across the wedge: on one side the gripper's other finger trails uphill and comes within a few
millimetres of the skin at the end (the exams' most common lost wedge), on the other it does not.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import grid_scene, tilted_frame

from deepmp_edge.planning import patch, surface
from deepmp_edge.safety.scene import Scene

CENTRE, RADIUS, HEIGHT = np.array([0.5, -0.05]), 0.07, 0.05
MARGIN, MAX_ROLL, LIFT_DEPTH, MAX_DEPTH = 0.007, 0.785, 0.007, 0.0075


def _height(xy: np.ndarray) -> np.ndarray:
    r2 = ((xy - CENTRE) ** 2).sum(axis=-1)
    return np.where(r2 < RADIUS**2, HEIGHT * (1 - r2 / RADIUS**2), 0.0)


@pytest.fixture(scope="module")
def dome() -> Scene:
    return grid_scene(_height, CENTRE, RADIUS + 0.03, spacing=0.003)


def _wedge(end: float, side: float, k: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Contacts (k, 3) pressed 3 mm along the normal from the top to ``end`` m outwards (+x),
    and level-hand frames (k, 3, 3) whose y axis is on ``side`` (+1 / -1) of the wedge."""
    xy = CENTRE + np.linspace(0.0, end, k)[:, None] * np.array([1.0, 0.0])
    n = np.column_stack([2 * HEIGHT * (xy[:, 0] - CENTRE[0]) / RADIUS**2, np.zeros(k), np.ones(k)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    points = np.column_stack([xy, _height(xy)]) - 0.003 * n
    start = tilted_frame(0.0, 0.0)
    if side * start[1, 1] < 0:
        start = start @ np.diag([-1.0, -1.0, 1.0])
    return points, surface.wedge_rotations(start, surface.cap_tilt(n, 0.7), np.array([1.0, 0.0]))


def test_the_tool_sits_behind_the_patch_face():
    """The hand and the other finger are behind the patch's pressing face (contact frame z < 0),
    so on a flat table under a vertical finger their gap is their nearest point's distance."""
    t = patch.tool_points()
    assert t.ndim == 2 and t.shape[1] == 3 and np.all(t[:, 2] < -0.01)
    table = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    rot = tilted_frame(0.0, 0.0)
    gap = patch.tool_gap(table, np.array([[0.5, 0.0, 0.0]]), rot[None])
    np.testing.assert_allclose(gap, [-t[:, 2].max()], atol=1e-12)


def test_a_roll_turns_about_the_finger_axis_only():
    rots = np.stack([tilted_frame(0.3, 0.5), tilted_frame(0.7, 2.0)])
    roll = np.array([0.2, -0.6])
    out = patch.roll_about_axis(rots, roll)
    np.testing.assert_allclose(out[:, :, 2], rots[:, :, 2], atol=1e-15)
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", out, out), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    angle = np.arctan2(np.einsum("ki,ki->k", out[:, :, 0], rots[:, :, 1]), np.einsum("ki,ki->k", out[:, :, 0], rots[:, :, 0]))
    np.testing.assert_allclose(angle, roll, atol=1e-12)


def test_a_wedge_whose_other_finger_trails_uphill_is_rolled_clear(dome):
    points, rots = _wedge(0.063, +1.0)
    before = patch.tool_gap(dome, points, rots)
    assert before.min() < MARGIN / 2  # the fault: the other finger a few millimetres off the skin
    roll, lift = patch.tool_roll(dome, points, rots, MARGIN, MAX_ROLL, LIFT_DEPTH, MAX_DEPTH)
    assert roll[0] == 0.0 and abs(roll[-1]) > 0.0  # the start is the robot's posture
    np.testing.assert_allclose(roll[len(roll) // 2:], roll[-1])  # held over the wedge's second half
    assert abs(roll[-1]) <= MAX_ROLL + 1e-12
    rolled = patch.roll_about_axis(rots, roll)
    expected = patch.patch_lift(dome, points, rolled, LIFT_DEPTH)
    expected[0] = 0.0
    np.testing.assert_array_equal(lift, expected)  # the lift that goes with the roll
    assert patch.tool_gap(dome, points, rolled).min() >= MARGIN
    deepest = max(patch.patch_depth(dome, points, rots).max(), MAX_DEPTH)
    assert patch.patch_depth(dome, points, rolled).max() <= deepest


@pytest.mark.parametrize("end,side", [(0.063, -1.0), (0.055, 1.0), (0.055, -1.0)])
def test_a_clear_wedge_is_not_rolled(dome, end, side):
    """With the other finger downhill, or short of the steepest slope, nothing turns."""
    points, rots = _wedge(end, side)
    assert patch.tool_gap(dome, points, rots).min() >= MARGIN
    roll, lift = patch.tool_roll(dome, points, rots, MARGIN, MAX_ROLL, LIFT_DEPTH, MAX_DEPTH)
    np.testing.assert_array_equal(roll, 0.0)
    expected = patch.patch_lift(dome, points, rots, LIFT_DEPTH)
    expected[0] = 0.0
    np.testing.assert_array_equal(lift, expected)
