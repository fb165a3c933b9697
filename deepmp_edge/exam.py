"""The whole examination as one plan: reach the nipple, then the seven wedge paths.

Sequence: RTP (home -> nipple), then for each wedge path k = 1..7: WPP k (nipple -> edge, from
the model), and a return (retreat from the edge, travel back hovering ``HOVER`` above the skin,
approach onto the nipple). Every segment starts exactly where the previous one ended and passes
the full safety stage on its own; the return segments are geometric (no model) and are checked
under the WPP contact rules (the tactile point never further than the configured lift from the
skin, nothing else touching).
"""

from __future__ import annotations

import numpy as np

from .promp import ProMPConfig
from .robot import forward_kinematics, inverse_kinematics

__all__ = ["HOVER", "RETURN_KNOTS", "return_trajectory", "plan_exam"]

#: Height of the return travel above the skin at its middle, metres (below the WPP lift limit).
HOVER = 0.010
#: Cartesian knots solved by IK along a return segment.
RETURN_KNOTS = 16


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def return_trajectory(q_from: np.ndarray, q_to: np.ndarray, scene, n_samples: int = 150) -> np.ndarray:
    """Joint trajectory from a contact at the edge back to a contact at the nipple.

    The contact point moves along the straight line (in plan view) between the two contacts,
    ``HOVER * sin(pi u)`` above the scene's surface, its approach axis turning smoothly from the
    start's to the goal's; IK solves ``RETURN_KNOTS`` knots, each seeded by the previous one, and a
    minimum-jerk time law samples the piecewise-linear joint path.

    Parameters
    ----------
    q_from, q_to : array (7,), joint states in contact at the edge and at the nipple
    scene : safety.Scene (its ``surface_height`` gives the skin below the path)

    Returns
    -------
    q : array, shape (n_samples, 7), starting at ``q_from`` and ending at ``q_to``
    """
    (p0, r0), (p1, r1) = forward_kinematics(q_from), forward_kinematics(q_to)
    u = np.linspace(0.0, 1.0, RETURN_KNOTS)
    xy = p0[None, :2] + u[:, None] * (p1[:2] - p0[:2])
    skin = np.asarray(scene.surface_height(xy), dtype=float)
    z_line = p0[2] + u * (p1[2] - p0[2])  # keeps the contacts' own indentation at both ends
    z = z_line + np.clip(skin - z_line, 0.0, None) + HOVER * np.sin(np.pi * u)
    a0, a1 = r0[:, 2], r1[:, 2]
    knots = [np.asarray(q_from, dtype=float)]
    for k in range(1, RETURN_KNOTS - 1):
        axis = (1 - u[k]) * a0 + u[k] * a1
        knots.append(inverse_kinematics(np.array([xy[k, 0], xy[k, 1], z[k]]), axis=axis, q0=knots[-1]))
    knots.append(np.asarray(q_to, dtype=float))
    knots = np.array(knots)  # [K, 7]
    s = _min_jerk(np.linspace(0.0, 1.0, n_samples)) * (RETURN_KNOTS - 1)
    return np.column_stack([np.interp(s, np.arange(RETURN_KNOTS), knots[:, j]) for j in range(7)])


def plan_exam(planner, image: np.ndarray, depth: np.ndarray, paths=range(1, 8)) -> list:
    """Plan RTP, then each wedge path with its return, as a list of verified segments.

    Raises whatever :meth:`Planner.plan` raises for the first segment that cannot be made safe:
    an examination is all or nothing.
    """
    import safety

    from .planner import Plan

    scene = planner.scene(depth, "rtp")
    rtp = planner.plan(image, depth, task="rtp", scene=scene)
    segments = [rtp]
    q_nipple = rtp.safe.q[-1]
    q_now = q_nipple
    cfg = ProMPConfig.for_task("wpp")
    for k in paths:
        wpp = planner.plan(image, depth, task="wpp", path=k, start_state=q_now, scene=scene)
        segments.append(wpp)
        back = return_trajectory(wpp.safe.q[-1], q_nipple, scene, cfg.n_samples)
        cov = np.eye(cfg.n_weights) * 1e-4
        safe = safety.make_safe(back, wpp.safe.q[-1], scene, "wpp", planner.safety_config, promp_config=cfg, weight_cov=cov)
        segments.append(
            Plan(
                task="wpp",
                model_id="return",
                sha256="",
                safe=safe,
                weights=safe.weights,
                weight_cov=cov,
                promp=cfg,
                raw_trajectory=back,
                ood_score=None,
                ood_threshold=None,
                contact_end=forward_kinematics(safe.q[-1])[0],
            )
        )
        q_now = safe.q[-1]
    return segments
