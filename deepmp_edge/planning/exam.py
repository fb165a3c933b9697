"""The whole examination as one plan: reach the nipple, then the seven wedge paths.

Sequence: RTP (home -> nipple), then for each wedge path k = 1..7 a transfer (lift off where the
finger is, travel hovering ``HOVER`` above the skin, come down where path k starts) and WPP k
(from the model, put onto the skin). Every segment starts exactly where the previous one ended
and passes the full safety stage on its own; transfers are geometric (no model) and are checked
under the 'transfer' contact rules (the tactile finger may touch only in the first and last
window of the segment, nothing else touching). A wedge path the safety stage refuses is left
out and reported.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import forward_kinematics, inverse_kinematics

__all__ = ["HOVER", "RETURN_KNOTS", "return_trajectory", "plan_exam"]

#: Height of a transfer above the skin at its middle, metres.
HOVER = 0.010
#: Cartesian knots solved by IK along a transfer.
RETURN_KNOTS = 16


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def return_trajectory(q_from: np.ndarray, q_to: np.ndarray, scene, n_samples: int = 150) -> np.ndarray:
    """Joint trajectory between two contacts on the skin: lift, travel hovering, come down.

    The contact point moves along the straight line (in plan view) between the two contacts,
    ``HOVER * sin(pi u)`` above the higher of that line and the scene's skin; the finger's
    orientation turns from the start's to the goal's along the geodesic; 6-DoF IK solves
    ``RETURN_KNOTS`` knots, each seeded by the previous one and pulled towards the straight joint
    path, and a minimum-jerk time law samples the piecewise-linear joint path.

    Parameters
    ----------
    q_from, q_to : array (7,), joint states in contact (end of a path, start of the next)
    scene : safety.Scene (its ``surface_height`` gives the skin below the path)

    Returns
    -------
    q : array, shape (n_samples, 7), starting at ``q_from`` and ending at ``q_to``
    """
    import pinocchio as pin

    (p0, r0), (p1, r1) = forward_kinematics(q_from), forward_kinematics(q_to)
    u = np.linspace(0.0, 1.0, RETURN_KNOTS)
    xy = p0[None, :2] + u[:, None] * (p1[:2] - p0[:2])
    skin = np.asarray(scene.surface_height(xy), dtype=float)
    z_line = p0[2] + u * (p1[2] - p0[2])  # keeps the contacts' own indentation at both ends
    z = z_line + np.clip(skin - z_line, 0.0, None) + HOVER * np.sin(np.pi * u)
    turn = pin.log3(r0.T @ r1)
    knots = [np.asarray(q_from, dtype=float)]
    for k in range(1, RETURN_KNOTS - 1):
        rot = r0 @ pin.exp3(u[k] * turn)
        seed = knots[-1] + (q_to - q_from) / (RETURN_KNOTS - 1)
        knots.append(inverse_kinematics(np.array([xy[k, 0], xy[k, 1], z[k]]), rotation=rot, q0=seed, rest_gain=0.5))
    knots.append(np.asarray(q_to, dtype=float))
    knots = np.array(knots)  # [K, 7]
    s = _min_jerk(np.linspace(0.0, 1.0, n_samples)) * (RETURN_KNOTS - 1)
    return np.column_stack([np.interp(s, np.arange(RETURN_KNOTS), knots[:, j]) for j in range(7)])


def _transfer(planner, q_from: np.ndarray, q_to: np.ndarray, scene):
    """A verified geometric segment between two contacts (no model)."""
    from deepmp_edge import safety

    from deepmp_edge.planning.planner import Plan

    cfg = ProMPConfig.for_task("wpp")
    back = return_trajectory(q_from, q_to, scene, cfg.n_samples)
    cov = np.eye(cfg.n_weights) * 1e-4
    safe = safety.make_safe(back, q_from, scene, "transfer", planner.safety_config, promp_config=cfg, weight_cov=cov)
    return Plan(
        task="transfer",
        model_id="transfer",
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


def plan_exam(planner, image: np.ndarray, depth: np.ndarray, paths=range(1, 8)) -> tuple[list, list]:
    """Plan RTP, then every wedge path that can be made safe, chained by transfer segments.

    Each wedge path k: the model predicts it, a transfer brings the finger from where it is
    (the nipple, or the end of the previous path) to the path's start on the skin, then the path
    itself; every segment passes the full safety stage and starts where the previous one ended.
    A wedge path that is refused (or whose transfer is) is left out and reported.

    Returns
    -------
    segments : list of planner.Plan, in execution order
    skipped : list of dict (path, reason), the wedge paths left out

    Raises
    ------
    OutOfDistribution, safety.PlanRefused, ...
        When the reach (RTP) itself is refused, or no wedge path at all can be planned.
    """
    from deepmp_edge import safety

    from deepmp_edge.planning.perception import DetectionError
    from deepmp_edge.planning.planner import SurfaceRefusal
    from deepmp_edge.core.robot import IKError

    scene = planner.scene(depth, "rtp")
    rtp = planner.plan(image, depth, task="rtp", scene=scene)
    segments, skipped = [rtp], []
    q_now = rtp.safe.q[-1]
    for k in paths:
        try:
            inf = planner.infer(image, depth, task="wpp", path=k, start_state=q_now)
            start = planner.wpp_start_state(inf, scene)
            transfer = _transfer(planner, q_now, start, scene)
            wpp = planner.plan_inference(inf, transfer.safe.q[-1], scene)
        except (safety.PlanRefused, SurfaceRefusal, IKError, DetectionError) as exc:
            skipped.append({"path": int(k), "reason": str(exc)})
            continue
        segments += [transfer, wpp]
        q_now = wpp.safe.q[-1]
    if len(segments) == 1:
        why = "; ".join(f"path {s['path']}: {s['reason']}" for s in skipped)
        raise safety.PlanRefused(f"no wedge path could be made safe ({why[:400]})", rtp.safe.report)
    return segments, skipped
