"""Contact on the measured skin: where the tactile patch presses, along which axis, in which joints.

The depth image gives the skin (the scene's height raster, base frame). A contact at plan-view
point ``xy`` is the skin point there moved ``indentation`` into the skin along its outward
normal, with the finger's approach axis (the contact frame's z) along minus that normal; the
rotation about the axis is left to the inverse kinematics, which stays near its seed (the
model's joints), so the model decides the wrist's branch and the camera decides the contact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.geometry import rotation_between
from deepmp_edge.core.robot import IKError, inverse_kinematics
from deepmp_edge.core.validate import as_array
from deepmp_edge.planning.perception import OBJECT_HEIGHT

__all__ = ["Contact", "align_z", "skin_normal", "skin_contact", "contact_state", "wedge_line", "surface_knots",
           "smooth_normals", "cap_tilt", "level_y", "wedge_rotations", "wedge_end"]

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

