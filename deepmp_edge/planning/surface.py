"""Contact on the measured skin: where the tactile patch presses, along which axis, in which joints.

The depth image gives the skin (the scene's height raster, base frame). A contact at plan-view
point ``xy`` is the skin point there moved ``indentation`` into the skin along its outward
normal, with the finger's approach axis (the contact frame's z) along minus that normal; the
rotation about the axis is left to the inverse kinematics, which stays near its seed (the
model's joints), so the model decides the wrist's branch and the camera decides the contact.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from deepmp_edge.core.geometry import rotation_between
from deepmp_edge.core.robot import HOME, IKError, TACTILE_OFFSET, forward_kinematics, inverse_kinematics
from deepmp_edge.core.validate import as_array
from deepmp_edge.planning.perception import OBJECT_HEIGHT
from deepmp_edge.safety.ray_depth import vertical_depth
from deepmp_edge.safety.robot_geometry import PATCH_CENTRE, PATCH_HALF, joint_poses, robot_geometry

__all__ = ["Contact", "align_z", "skin_normal", "skin_contact", "contact_state", "wedge_line", "surface_knots",
           "smooth_normals", "cap_tilt", "level_y", "wedge_rotations", "wedge_end", "patch_box", "patch_lift",
           "patch_depth", "face_depth",            "tool_points", "roll_about_axis", "tool_gap", "tool_roll"]

#: Accepted IK residual of a wedge's contact knots (metres plus radians): 0.3 mm. Near a joint
#: limit the residual stalls just above IK's default 1e-4 (1.0-1.5e-4 on the latency bench's
#: frame, where three wedge attempts failed that way); a knot is a via-point of a ProMP that
#: deviates from it by about a millimetre between knots, checked against a band of 0.5-8 mm.
KNOT_TOLERANCE = 3e-4


@dataclass(frozen=True)
class Contact:
    """Contact points on the skin.

    Attributes
    ----------
    point : array, shape (P, 3), the patch's target, base frame
    normal : array, shape (P, 3), outward unit skin normal there
    skin : array, shape (P, 3), the skin point above ``point`` along the normal
    """

    point: np.ndarray
    normal: np.ndarray
    skin: np.ndarray


def skin_normal(scene, xy: np.ndarray, span: float) -> np.ndarray:
    """Outward unit normal of the scene's skin above points ``xy`` (P, 2), shape (P, 3).

    The normal of the least-squares plane through the surface heights on a 7 x 7 grid within
    ``span`` of each point: robust to the depth's noise and holes and to the nipple's bump.
    """
    xy = as_array("xy", xy, shape=(None, 2))
    g = np.linspace(-span, span, 7)
    dx, dy = [a.ravel() for a in np.meshgrid(g, g)]  # [49]
    pts = xy[:, None, :] + np.stack([dx, dy], axis=1)[None]  # [P, 49, 2]
    h = np.asarray(scene.surface_height(pts.reshape(-1, 2)), dtype=float).reshape(len(xy), -1)
    a = np.column_stack([dx, dy, np.ones_like(dx)])  # h = gx dx + gy dy + c
    coef = np.linalg.lstsq(a, h.T, rcond=None)[0]  # [3, P]
    n = np.column_stack([-coef[0], -coef[1], np.ones(len(xy))])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def skin_contact(scene, xy: np.ndarray, indentation: float, span: float) -> Contact:
    """Contacts pressed ``indentation`` into the skin along its normal above ``xy`` (P, 2)."""
    xy = as_array("xy", xy, shape=(None, 2))
    n = skin_normal(scene, xy, span)
    skin = np.column_stack([xy, scene.surface_height(xy)])
    return Contact(point=skin - indentation * n, normal=n, skin=skin)


def align_z(rot: np.ndarray, z_des: np.ndarray) -> np.ndarray:
    """``rot`` (3, 3) turned by the smallest rotation that takes its z axis onto unit ``z_des``."""
    return rotation_between(rot[:, 2], z_des) @ rot


def contact_state(q_seed: np.ndarray, contact: Contact, k: int = 0, rest_gain: float = 0.5) -> np.ndarray:
    """Joints (7,) with the tactile patch at ``contact.point[k]`` along ``-contact.normal[k]``.

    5-DoF inverse kinematics from ``q_seed``, pulled towards it in the null space.

    Raises
    ------
    IKError
    """
    q_seed = as_array("q_seed", q_seed, shape=(7,))
    return inverse_kinematics(contact.point[k], axis=-contact.normal[k], q0=q_seed, rest_gain=rest_gain)


def wedge_line(start_xy: np.ndarray, end_xy: np.ndarray, model_xy: np.ndarray,
               max_lateral: float) -> tuple[np.ndarray, float]:
    """Plan-view knots of a wedge: the straight line from start to end, plus the model's bow.

    Knots are spaced evenly along the line (the safety stage's retiming decides the time law);
    the model's contact path (K, 2) contributes its sideways deviation from its own chord,
    clipped to ``max_lateral`` and zero at both ends.

    Returns
    -------
    xy : array, shape (K, 2), from ``start_xy`` to ``end_xy``
    clipped : float, largest sideways deviation removed, metres
    """
    start_xy = as_array("start_xy", start_xy, shape=(2,))
    end_xy = as_array("end_xy", end_xy, shape=(2,))
    model_xy = as_array("model_xy", model_xy, shape=(None, 2))
    chord = end_xy - start_xy
    length = float(np.linalg.norm(chord))
    k = len(model_xy)
    u = np.linspace(0.0, 1.0, k)
    if length < 1e-6:
        return np.repeat(start_xy[None], k, axis=0), 0.0
    m_chord = model_xy[-1] - model_xy[0]
    m_len = float(np.linalg.norm(m_chord))
    if m_len < 1e-6:
        lat = np.zeros(k)
    else:
        m_perp = np.array([-m_chord[1], m_chord[0]]) / m_len
        lat = (model_xy - model_xy[0]) @ m_perp  # the model's bow off its own chord [K]
    lat_c = np.clip(lat, -max_lateral, max_lateral)
    lat_c[0] = lat_c[-1] = 0.0
    d = chord / length
    perp = np.array([-d[1], d[0]])
    xy = start_xy + u[:, None] * chord + lat_c[:, None] * perp
    return xy, float(np.max(np.abs(lat - lat_c)))


def smooth_normals(normals: np.ndarray, first: np.ndarray | None = None, degree: int = 2) -> np.ndarray:
    """Normals along a path (K, 3) smoothed by a low-order polynomial in the knot index.

    The measured skin's normal turns by 5-10 degrees between neighbouring knots near the
    nipple's bump and then steadies; a finger that followed it exactly would kink the wrist
    (joint second differences of 0.3 rad), which a ProMP of 10 basis functions cannot follow.
    The polynomial keeps the overall turn (within about 10 degrees of the measured normal) and
    removes the kinks. ``first`` (3,), when given, is held exactly at knot 0 (the robot's axis).
    """
    normals = as_array("normals", normals, shape=(None, 3))
    k = len(normals)
    if k <= degree + 1:
        return normals.copy()
    u = np.linspace(0.0, 1.0, k)
    w = np.ones(k)
    target = normals.copy()
    if first is not None:
        target[0] = as_array("first", first, shape=(3,))
        w[0] = 1e3
    coef = [np.polyfit(u, target[:, j], degree, w=w) for j in range(3)]
    out = np.column_stack([np.polyval(c, u) for c in coef])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def cap_tilt(normals: np.ndarray, max_tilt: float) -> np.ndarray:
    """Unit normals (K, 3) leaned back towards vertical so none is tilted more than ``max_tilt`` (rad).

    The finger then presses slightly off the normal on the phantom's steep outer slope (50
    degrees at the wedge's end), which keeps the hand and the wrist up, away from the table.
    """
    n = as_array("normals", normals, shape=(None, 3))
    tilt = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    over = tilt > max_tilt
    if not np.any(over):
        return n.copy()
    out = n.copy()
    h = np.linalg.norm(n[over, :2], axis=1, keepdims=True)
    out[over, :2] = n[over, :2] / h * np.sin(max_tilt)
    out[over, 2] = np.cos(max_tilt)
    return out


def level_y(direction: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The horizontal unit vector (3,) across a wedge's plan-view ``direction`` (2,), on the side
    of ``reference`` (3,): the hand's y axis that keeps the hand level while the finger tilts
    along the wedge (its wide side then never dips towards the table)."""
    d = as_array("direction", direction, shape=(2,))
    y = np.array([-d[1], d[0], 0.0]) / max(float(np.linalg.norm(d)), 1e-12)
    return y if float(y @ reference) >= 0 else -y


def wedge_rotations(start_rot: np.ndarray, normals: np.ndarray, direction: np.ndarray,
                    turn_fraction: float = 0.5) -> np.ndarray:
    """Finger orientations (K, 3, 3) along a wedge: z along minus the skin normal, the hand level.

    The hand's y axis turns from the start's (the robot's wrist) to :func:`level_y` over the
    first ``turn_fraction`` of the knots, and is kept orthogonal to the finger's axis.
    """
    normals = as_array("normals", normals, shape=(None, 3))
    y0 = np.asarray(start_rot, dtype=float)[:, 1]
    yt = level_y(direction, y0)
    k = len(normals)
    w = np.minimum(1.0, (np.arange(k) / max(k - 1, 1)) / turn_fraction)[:, None]  # [K, 1]
    z = -normals  # [K, 3]
    y = (1 - w) * y0 + w * yt
    y = y - (y[:, 0] * z[:, 0] + y[:, 1] * z[:, 1] + y[:, 2] * z[:, 2])[:, None] * z
    y /= np.sqrt(y[:, 0] * y[:, 0] + y[:, 1] * y[:, 1] + y[:, 2] * y[:, 2])[:, None]
    x = np.column_stack([y[:, 1] * z[:, 2] - y[:, 2] * z[:, 1], y[:, 2] * z[:, 0] - y[:, 0] * z[:, 2],
                         y[:, 0] * z[:, 1] - y[:, 1] * z[:, 0]])  # y x z
    return np.stack([x, y, z], axis=2)  # columns x, y, z


def surface_knots(q_start: np.ndarray, contact: Contact, rotations: np.ndarray, rest_gain: float,
                  max_jump: float = 0.7, tol: float = KNOT_TOLERANCE) -> np.ndarray:
    """Joint knots (K, 7) through contacts ``contact`` (K points) at ``rotations`` (K, 3, 3),
    starting exactly at ``q_start``.

    Knot k is solved by 6-DoF IK from knot k-1, pulled towards it in the null space (the elbow
    stays where the robot has it); where that orientation is out of the wrist's range, by 5-DoF
    IK (the finger's axis only).

    ``tol``: each knot's accepted IK residual (metres plus radians; :data:`KNOT_TOLERANCE`).

    Raises
    ------
    IKError : a contact has no joint-limit-respecting solution near the chain, or the chain
        jumps more than ``max_jump`` (rad) between knots (another IK branch)
    """
    out = np.empty((len(contact.point), 7))
    out[0] = as_array("q_start", q_start, shape=(7,))
    for k in range(1, len(out)):
        try:
            out[k] = inverse_kinematics(contact.point[k], rotation=rotations[k], q0=out[k - 1], rest_gain=rest_gain,
                                        max_iter=600, tol=tol)
        except IKError:  # the level hand is out of the wrist's range here: let it turn about the finger
            try:
                out[k] = inverse_kinematics(contact.point[k], axis=rotations[k][:, 2], q0=out[k - 1],
                                            rest_gain=rest_gain, max_iter=600, tol=tol)
            except IKError as exc:
                raise IKError(f"wedge knot {k} of {len(out) - 1}: no joint-limit-respecting posture continues the "
                              f"chain ({exc})", exc.residual, exc.q) from None
        jump = float(np.max(np.abs(out[k] - out[k - 1])))
        if jump > max_jump:
            raise IKError(f"wedge knot {k}: the joint chain jumps by {jump:.2f} rad (another IK branch)", 0.0, out[k])
    return out


def wedge_end(scene, start_xy: np.ndarray, angle: float, end_height: float, inset: float = 0.01,
              object_height: float = OBJECT_HEIGHT, reach: float = 0.15, step: float = 0.001,
              min_outside: float = 0.005) -> np.ndarray | None:
    """Where a wedge from ``start_xy`` (2,) along plan-view ``angle`` (rad) ends on the measured
    skin, (3,) base frame; None when no skin there is ``end_height`` high.

    Walks outwards over the scene's height field (base-frame x, y: what the depth saw at that
    point, not the pixel that sees the table point below it, which on a 26 mm high slope seen
    from 0.55 m is up to ~10 mm further along the camera's ray). The end is the outermost point
    whose skin is at least ``end_height`` above the table and at least ``inset`` inside the
    footprint's edge: the start of the first run of ``min_outside`` whose skin is at most
    ``object_height`` high (a depth hole on the slope, which the scene fills with the table,
    is shorter than that and does not end the phantom). The rule of
    :func:`deepmp_edge.sim.demonstrations.wpp_end_radius`, measured instead of known.
    """
    start_xy = as_array("start_xy", start_xy, shape=(2,))
    steps = np.arange(0.0, reach, step)
    xy = start_xy[None] + steps[:, None] * np.array([np.cos(angle), np.sin(angle)])
    h = np.asarray(scene.surface_height(xy), dtype=float) - scene.table_height
    outside = h <= object_height
    run = max(1, int(round(min_outside / step)))
    runs = np.convolve(outside.astype(int), np.ones(run, dtype=int), mode="valid") == run  # [S - run + 1]
    edge = steps[int(np.argmax(runs))] if runs.any() else steps[-1]
    high = np.flatnonzero((h >= max(end_height, object_height)) & (steps <= edge - inset))
    if len(high) == 0:
        return None
    k = int(high[-1])
    return np.array([xy[k, 0], xy[k, 1], scene.table_height + h[k]])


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
    back by that limit along its axis and refuses any contact with the skin mesh left). The test
    here is the same one on the same mesh (the scene's phantom vertices, not its 3 mm raster,
    which flattens the bump): every vertex is taken into each contact frame, and one inside the
    box's footprint that reaches past the face moved back by ``max_depth`` sets the contact's
    move (exact in one step: a move along the axis keeps the footprint). ``points`` (K, 3) and
    ``rotations`` (K, 3, 3; contact frames, z the approach axis) are base frame; metres.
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
    depth = np.maximum(past.max(axis=1) + max_depth, face_depth(scene, points, rotations))
    return np.maximum(depth - max_depth, 0.0)


def face_depth(scene, points: np.ndarray, rotations: np.ndarray, grid: int = 13, iterations: int = 4,
               step: float = 0.001, tol: float = 2e-4) -> np.ndarray:
    """How far (K,) the measured skin reaches into the tactile patch along its finger's axis
    over the patch's whole pressing face, metres (0 where it does not reach the face).

    The skin mesh's vertices inside the face's footprint miss the skin's highest points on the
    footprint's edge, where its triangles cross the box's sides: on the dome's outer slope the
    safety stage's box-against-mesh test (stage 6) found the skin 8.1 mm into a patch whose
    vertices read 6.0 mm. Here the skin is met along the axis from a ``grid`` x ``grid`` lattice
    on the face, edges included: ``iterations`` chord steps on the skin mesh itself (its heights
    by vertical ray casting, :func:`deepmp_edge.safety.ray_depth.vertical_depth`; the scene's
    height raster differs from the mesh by up to a millimetre on the curved flank), with the
    slope under the face by central differences over ``step``; a lattice point whose steps end
    more than ``tol`` off the skin (the axis grazing a cliff of the mesh, the table's edge)
    does not count (on development wedges such points read 20-80 mm). On the dome's flank the
    lattice reads within a millimetre of stage 6's box test (a ridge of the mesh between two
    lattice points on the face's edge is what it misses). ``points`` (K, 3), ``rotations``
    (K, 3, 3; contact frames, z the approach axis): base frame, metres."""
    points = as_array("points", points, shape=(None, 3))
    lo, hi = patch_box()
    u = np.linspace(0.0, 1.0, grid)
    fx, fy = np.meshgrid(lo[0] + u * (hi[0] - lo[0]), lo[1] + u * (hi[1] - lo[1]))
    face = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])  # [G, 3] on the face, z = 0
    c = points[:, None, :] + np.einsum("kij,gj->kgi", rotations, face)  # [K, G, 3]
    a = np.broadcast_to(rotations[:, None, :, 2], c.shape)  # the approach axis, into the skin
    v = np.asarray(scene.phantom_vertices, dtype=float).reshape(-1, 3)
    f = np.asarray(scene.phantom_faces, dtype=np.int64).reshape(-1, 3)

    def height(xy: np.ndarray) -> np.ndarray:  # the skin mesh's top above xy (P, 2): stage 6's surface
        return vertical_depth(np.column_stack([xy, np.zeros(len(xy))]), v, f, scene.table_height)

    t = np.zeros(c.shape[:2])
    xy = c[..., :2].reshape(-1, 2)
    ex, ey = np.array([step, 0.0]), np.array([0.0, step])
    hx = (height(xy + ex) - height(xy - ex)) / (2 * step)
    hy = (height(xy + ey) - height(xy - ey)) / (2 * step)
    dg = (a[..., 2].ravel() - hx * a[..., 0].ravel() - hy * a[..., 1].ravel()).reshape(t.shape)
    dg = np.where(np.abs(dg) > 0.1, dg, np.copysign(0.1, dg))
    for _ in range(iterations):  # g(t) = z(t) - h(xy(t)) = 0: the skin along the axis (the slope at t = 0)
        h = height((c[..., :2] + t[..., None] * a[..., :2]).reshape(-1, 2)).reshape(t.shape)
        t = t - (c[..., 2] + t * a[..., 2] - h) / dg
    h = height((c[..., :2] + t[..., None] * a[..., :2]).reshape(-1, 2)).reshape(t.shape)
    met = np.abs(c[..., 2] + t * a[..., 2] - h) <= tol  # where the steps met the skin (not over a cliff)
    return np.maximum(np.where(met, -t, 0.0).max(axis=1), 0.0)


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
