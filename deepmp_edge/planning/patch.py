"""The finger against the measured skin: how deep the tactile patch presses, how far the hand and
the gripper's other finger stay off it, and the contact moves that keep both within bounds.

The tactile patch is a flat 20 x 24 mm box on the left finger, its pressing face through the
contact point (:data:`deepmp_edge.safety.robot_geometry.PATCH_CENTRE`); the safety stage refuses a
patch pressed deeper than its limit (stage 6 moves it back by the limit and refuses any contact
with the skin mesh left) and a hand or other finger within its tool clearance of the skin. A
wedge's contacts (:mod:`deepmp_edge.planning.surface`) are eased back along the finger
(:func:`patch_lift`) and the hand rolled about the finger (:func:`tool_roll`) so that the plan
the safety stage judges keeps within both.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.core.robot import HOME, TACTILE_OFFSET, forward_kinematics
from deepmp_edge.core.validate import as_array
from deepmp_edge.safety.coal_model import phantom_bvh
from deepmp_edge.safety.robot_geometry import PATCH_CENTRE, PATCH_HALF, joint_poses, robot_geometry

__all__ = ["patch_box", "patch_lift", "box_depth", "patch_depth", "tool_points", "roll_about_axis", "tool_gap",
           "tool_roll"]


def patch_box() -> tuple[np.ndarray, np.ndarray]:
    """The tactile patch's box in the contact frame: lower and upper corners (3,) each. The contact
    point (the frame's origin) lies on its pressing face, z = 0; the box extends back along -z."""
    centre = PATCH_CENTRE - TACTILE_OFFSET  # the contact frame is the finger's, moved to the contact point
    return centre - PATCH_HALF, centre + PATCH_HALF


def patch_lift(scene, points: np.ndarray, rotations: np.ndarray, max_depth: float) -> np.ndarray:
    """How far (K,) to move each contact back along its finger's axis so that no point of the
    measured skin lies in the tactile patch moved back by ``max_depth``, i.e. nowhere does the
    patch press the skin deeper than that along its axis.

    The contact point is pressed a few millimetres in, but the patch is 20 x 24 mm and flat:
    beside the nipple (5-10 mm from it, the finger tilting off the dome) its edge covers the
    nipple's bump, which stands several millimetres above the skin under the contact point, and
    would press it deeper than the safety stage's indentation limit (stage 6 moves the finger
    back by that limit along its axis and refuses any contact with the skin mesh left); on the
    steep outer slope its uphill edge digs in. The test here is the same one on the same mesh
    (the scene's phantom vertices and faces, not its 3 mm raster, which flattens the bump):
    every vertex is taken into each contact frame, and one inside the box's footprint that
    reaches past the face moved back by ``max_depth`` sets the contact's move (exact in one
    step: a move along the axis keeps the footprint); where the mesh's triangles cross the box's
    sides between vertices, stage 6's own box test (:func:`box_depth`) sets it. ``points``
    (K, 3) and ``rotations`` (K, 3, 3; contact frames, z the approach axis) are base frame;
    metres.
    """
    points = as_array("points", points, shape=(None, 3))
    rotations = as_array("rotations", rotations, shape=(len(points), 3, 3))
    lift = np.zeros(len(points))
    v = np.asarray(scene.phantom_vertices, dtype=float).reshape(-1, 3)
    if not scene.has_phantom or len(v) == 0:
        return lift
    lo, hi = patch_box()
    reach = float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi)))) + max_depth
    near = np.all((v[:, :2] >= points[:, :2].min(axis=0) - reach) & (v[:, :2] <= points[:, :2].max(axis=0) + reach), axis=1)
    v = v[near]
    if len(v) == 0:
        return lift
    local = np.einsum("kji,kvj->kvi", rotations, v[None, :, :] - points[:, None, :])  # [K, V, 3] R^T (v - p)
    inside = (np.all((local[..., :2] >= lo[:2]) & (local[..., :2] <= hi[:2]), axis=2)
              & (local[..., 2] >= lo[2] - max_depth - 0.05))
    past = np.where(inside, -max_depth - local[..., 2], -np.inf)  # > 0: the skin reaches past the moved-back face
    depth = np.maximum(past.max(axis=1) + max_depth, box_depth(scene, points, rotations, above=max_depth))
    return np.maximum(depth - max_depth, 0.0)


def box_depth(scene, points: np.ndarray, rotations: np.ndarray, above: float = 0.0, reach: float = 0.03,
              resolution: float = 5e-5) -> np.ndarray:
    """How far (K,) the measured skin mesh reaches into the tactile patch's box along its finger's
    axis: the least move back along the axis after which the box no longer touches the mesh,
    metres (at most ``reach``), by bisection to ``resolution``; 0 where it reaches no further
    than ``above`` (one collision call for such a contact).

    The safety stage's own test (stage 6 moves the tactile finger back by its 8 mm limit and
    refuses any contact with this mesh left), with coal on the same mesh. The mesh's vertices
    inside the box's footprint miss the skin's highest points on the footprint's edge, where its
    triangles cross the box's sides: on the dome's outer slope stage 6 found the skin 8.1 mm
    into a patch whose vertices read 6.0 mm (and a lattice of points on the face, stepped along
    the axis on the height raster, read 7.0 where stage 6 found 8.3). A collision call costs
    some 40 microseconds; a contact deeper than ``above`` takes about 10 more. ``points`` (K, 3), ``rotations`` (K, 3, 3; contact
    frames, z the approach axis): base frame, metres."""
    import coal

    points = as_array("points", points, shape=(None, 3))
    out = np.zeros(len(points))
    if not scene.has_phantom or len(scene.phantom_faces) == 0:
        return out
    bvh, origin = phantom_bvh(scene), coal.Transform3s()
    lo, hi = patch_box()
    box, centre = coal.Box(*(hi - lo)), (lo + hi) / 2
    request = coal.CollisionRequest()
    steps = int(np.ceil(np.log2(max(reach - above, resolution) / resolution)))
    for k, (p, r) in enumerate(zip(points, rotations)):
        c = p + r @ centre

        def touches(back: float) -> bool:
            return coal.collide(box, coal.Transform3s(r, c - back * r[:, 2]), bvh, origin, request,
                                coal.CollisionResult()) > 0

        if not touches(above):
            continue
        if touches(reach):
            out[k] = reach
            continue
        a, b = above, reach
        for _ in range(steps):
            m = 0.5 * (a + b)
            a, b = (m, b) if touches(m) else (a, m)
        out[k] = b
    return out


def patch_depth(scene, points: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """How deep (K,) the tactile patch's deepest corner is below the measured skin along its
    normal with the contact frame at ``points`` (K, 3), ``rotations`` (K, 3, 3)
    (:meth:`~deepmp_edge.safety.scene.Scene.normal_depth`: the measure of the safety stage's
    contact rule, whose limit is 8 mm), metres. On the dome's steep outer slope, with the finger
    at its tilt cap, the patch's uphill corner is some millimetres deeper than the contact point."""
    points = as_array("points", points, shape=(None, 3))
    lo, hi = patch_box()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])  # [8, 3]
    v = points[:, None, :] + np.einsum("kij,vj->kvi", rotations, corners)  # [K, 8, 3]
    return scene.normal_depth(v.reshape(-1, 3)).reshape(len(points), -1).max(axis=1)


@lru_cache(maxsize=1)
def tool_points() -> np.ndarray:
    """The collision-mesh vertices of the hand and of the gripper's other finger (the safety
    stage's 'tool' group) in the contact frame, shape (V, 3), metres (read-only). Both ride on
    joint 7 with the contact frame, so the placement is the same at every posture."""
    geo = robot_geometry()
    j7 = joint_poses(HOME[None])[0, 7]  # base <- joint 7
    p, r = forward_kinematics(HOME)  # base <- contact frame
    v = np.concatenate([geo.vertices[g] for g in geo.indices("tool")])  # joint 7 frame
    out = (v @ j7[:3, :3].T + j7[:3, 3] - p) @ r  # R^T (x - p), row-wise
    out.setflags(write=False)
    return out


def roll_about_axis(rotations: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Contact frames (K, 3, 3) turned by ``roll`` (K,) rad about their own z (the finger's axis)."""
    rotations = as_array("rotations", rotations, shape=(None, 3, 3))
    roll = as_array("roll", roll, shape=(len(rotations),))
    c, s = np.cos(roll), np.sin(roll)
    out = rotations.copy()
    out[:, :, 0] = c[:, None] * rotations[:, :, 0] + s[:, None] * rotations[:, :, 1]
    out[:, :, 1] = -s[:, None] * rotations[:, :, 0] + c[:, None] * rotations[:, :, 1]
    return out


def tool_gap(scene, points: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """How high (K,) the hand and the gripper's other finger stay above the measured skin with
    the contact frame at ``points`` (K, 3), ``rotations`` (K, 3, 3): the least height of any of
    their vertices above the skin below it, metres. On the dome's outer slope the vertical gap
    reads below the safety stage's distance to the skin mesh (2.8 mm where it measured 3.6 mm
    at a development wedge's end), so a margin on it is a margin on that distance."""
    points = as_array("points", points, shape=(None, 3))
    v = points[:, None, :] + np.einsum("kij,vj->kvi", rotations, tool_points())  # [K, V, 3]
    h = np.asarray(scene.surface_height(v[..., :2].reshape(-1, 2)), dtype=float).reshape(v.shape[:2])
    return (v[..., 2] - h).min(axis=1)


def tool_roll(scene, points: np.ndarray, rotations: np.ndarray, margin: float, max_roll: float, lift_depth: float,
              max_depth: float, steps: int = 9, turn_fraction: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A wedge's roll about the finger (K,) rad that keeps the hand and the gripper's other
    finger ``margin`` above the measured skin (:func:`tool_gap`), zero where they are already.

    The hand is held level across the wedge (:func:`wedge_rotations`); on the dome's steep outer
    slope, with the finger at its tilt cap, the other finger's far corner (24 mm behind the
    contact point) then trails uphill and comes within the safety stage's 4 mm tool clearance of
    the skin at the wedge's end. A roll about the finger's axis swings it round, off the slope,
    but turns the patch's diagonal uphill, which presses its corner deeper
    (:func:`patch_depth`). Rolls of ``max_roll`` * i / ``steps`` (i = 1 .. steps, either sense,
    the smaller first) grow linearly from zero at the wedge's start (the robot's posture) to
    their full value at ``turn_fraction`` of its knots, as the hand turns level, and hold it to
    the end (a wrist still turning where the finger tilts most bends the ProMP between
    via-points). Each is judged with its contacts eased back as the wedge will be
    (:func:`patch_lift` to ``lift_depth``, the start held): the first that keeps every knot
    ``margin`` above the skin without pressing the patch deeper than it is unrolled, or than
    ``max_depth``, is taken, else none. ``points`` (K, 3) and ``rotations`` (K, 3, 3): base
    frame, metres.

    Returns
    -------
    roll : array, shape (K,), rad (all zero: the hand stays level)
    lift : array, shape (K,), the contacts' :func:`patch_lift` with that roll (0 at the start)"""
    points = as_array("points", points, shape=(None, 3))

    def judged(rot: np.ndarray) -> tuple[float, float, np.ndarray]:
        lift = patch_lift(scene, points, rot, lift_depth)
        lift[0] = 0.0
        eased = points - lift[:, None] * rot[:, :, 2]
        return float(tool_gap(scene, eased, rot).min()), float(patch_depth(scene, eased, rot).max()), lift

    zero = np.zeros(len(points))
    gap, depth, level = judged(rotations)
    if gap >= margin:
        return zero, level
    deepest = max(depth, max_depth)
    ramp = np.minimum(1.0, np.linspace(0.0, 1.0, len(points)) / turn_fraction)
    for i in range(1, steps + 1):
        for sign in (1.0, -1.0):
            roll = sign * max_roll * i / steps * ramp
            gap, depth, lift = judged(roll_about_axis(rotations, roll))
            if gap >= margin and depth <= deepest:
                return roll, lift
    return zero, level
