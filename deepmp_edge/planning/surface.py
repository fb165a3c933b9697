"""Surface following for wedge paths: the model gives the path, the depth gives the skin.

A learned WPP trajectory is tens of millimetres off in places (the paper's AveED is 50-60 mm, ours
is of that order), far more than the few millimetres of indentation a palpation needs: executed
as predicted, it would press too deep in one place and lift off in another, and the safety stage
refuses it. The planner therefore keeps what the model is good at (the direction and end of the
path, its timing, the wrist's branch) and takes the contact from the measured surface: each knot's
contact point is moved vertically onto the scene's skin minus a stated indentation, the tactile
finger is turned along the skin's normal, and inverse kinematics, seeded from the model's own
joints, gives the joint knots. The size of that correction is reported, and bounded by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.robot import forward_kinematics, inverse_kinematics
from deepmp_edge.core.validate import as_array

__all__ = ["INDENTATION", "KNOTS", "NORMAL_SPAN", "SurfacePath", "contact_state", "follow_surface", "skin_normal"]

#: Indentation of the tactile patch into the skin along the path, metres (the demonstrations: 2-4 mm).
INDENTATION = 0.003
#: Knots solved by inverse kinematics along a path.
KNOTS = 24
#: Null-space pull of the IK towards its seed (the model's joints), see robot.inverse_kinematics.
REST_GAIN = 0.5
#: Half-width of the patch whose fitted plane gives the skin's normal, metres (smooths sensor noise
#: and the nipple's bump, as the demonstrations' patch normal does).
NORMAL_SPAN = 0.015


@dataclass(frozen=True)
class SurfacePath:
    """A surface-following joint trajectory.

    Attributes
    ----------
    q : array, shape (T, 7), starting exactly at the start state
    correction : float
        Largest vertical distance between a knot's predicted contact point and the skin (minus
        the indentation), metres: how far the model was off the surface.
    contact : array, shape (KNOTS, 3), corrected contact points (base frame)
    """

    q: np.ndarray
    correction: float
    contact: np.ndarray


def skin_normal(scene, xy: np.ndarray, span: float = NORMAL_SPAN) -> np.ndarray:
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


def _align_z(rot: np.ndarray, z_des: np.ndarray) -> np.ndarray:
    """``rot`` turned by the smallest rotation that takes its z axis onto ``z_des`` (unit)."""
    z = rot[:, 2]
    axis = np.cross(z, z_des)
    s, c = np.linalg.norm(axis), float(np.clip(z @ z_des, -1.0, 1.0))
    if s < 1e-12:
        return rot.copy()
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    turn = np.eye(3) + s * kx + (1 - c) * kx @ kx  # Rodrigues
    return turn @ rot


def contact_state(q_seed: np.ndarray, xy: np.ndarray, scene, indentation: float = INDENTATION) -> np.ndarray:
    """Joints with the tactile point pressed into the skin above ``xy`` along its normal.

    The orientation is ``q_seed``'s, turned minimally onto the normal (the rule every knot of
    :func:`follow_surface` uses), solved by IK from ``q_seed``.

    Returns
    -------
    q : array (7,)
    """
    xy = as_array("xy", xy, shape=(2,))
    z = float(scene.surface_height(xy[None])[0]) - indentation
    _, rot = forward_kinematics(as_array("q_seed", q_seed, shape=(7,)))
    target = _align_z(rot, -skin_normal(scene, xy[None])[0])
    return inverse_kinematics(np.array([xy[0], xy[1], z]), rotation=target, q0=q_seed, rest_gain=REST_GAIN)


def follow_surface(
    q_pred: np.ndarray,
    start_state: np.ndarray,
    scene,
    indentation: float = INDENTATION,
    knots: int = KNOTS,
    min_height: float | None = None,
) -> SurfacePath:
    """Put a predicted wedge path onto the measured skin.

    Parameters
    ----------
    q_pred : array, shape (T, 7), the model's trajectory on a uniform phase grid
    start_state : array, shape (7,), the robot's joints in contact at the path's start
    scene : safety.Scene (``surface_height`` of the skin, base frame)
    indentation : float, metres below the skin (vertical)
    min_height : float, optional
        The path stops where the skin is lower than this above the table (metres); the
        demonstrations end where it is ``data.demos.WPP_END_HEIGHT`` high.

    Returns
    -------
    SurfacePath whose ``q`` has T samples on the same phase grid, linear between knots.

    Raises
    ------
    IKError
        When a corrected knot has no joint-limit-respecting solution.
    """
    q_pred = as_array("q_pred", q_pred, shape=(None, 7))
    start = as_array("start_state", start_state, shape=(7,))
    n_t = len(q_pred)
    idx = np.unique(np.round(np.linspace(0, n_t - 1, knots)).astype(int))
    pred_pos, pred_rot = forward_kinematics(q_pred[idx])
    xy = pred_pos[:, :2].copy()
    xy[0] = forward_kinematics(start)[0][:2]
    skin = np.asarray(scene.surface_height(xy), dtype=float)
    # how far the model's contact is off the skin (vertically), before any truncation
    off = np.abs(pred_pos[1:, 2] - (skin[1:] - indentation))
    correction = float(off.max()) if len(off) else 0.0
    if min_height is not None:
        # the path ends where the skin first falls below min_height: later knots hold there
        low = np.flatnonzero(skin - scene.table_height < min_height)
        low = low[low > 0]
        if len(low):
            xy[low[0]:] = xy[max(low[0] - 1, 0)]
            skin[low[0]:] = skin[max(low[0] - 1, 0)]
    z = skin - indentation
    contact = np.column_stack([xy, z])
    normals = skin_normal(scene, xy)
    out = np.empty((len(idx), 7))
    out[0] = start
    for k in range(1, len(idx)):
        # the model's orientation, turned minimally so the finger presses along the normal: the
        # rotation about the approach axis (the wrist) stays the model's, so no branch flips
        rot = _align_z(pred_rot[k], -normals[k])
        seed = out[k - 1] + (q_pred[idx[k]] - q_pred[idx[k - 1]])
        out[k] = inverse_kinematics(contact[k], rotation=rot, q0=seed, rest_gain=REST_GAIN)
    q = np.column_stack([np.interp(np.arange(n_t), idx, out[:, j]) for j in range(7)])
    return SurfacePath(q=q, correction=correction, contact=contact)
