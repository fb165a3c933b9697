"""Transfers between two contacts on the skin: the exam's segments that no model plans.

Between wedges the finger lifts off where it is, travels hovering ``PlanningConfig.hover`` above
the skin and comes down on the nipple (:func:`transfer_trajectory`); a re-posture the hovering
transfer cannot make safely, or makes only slowly (the arm swinging round with the finger near the
skin, at the contact-speed cap), rises high, changes the arm's configuration in free space and
comes straight down (:func:`high_transfer_trajectory`). :func:`plan_transfer` makes the ProMP of such a
path, held exactly at both contacts, and passes it through the full safety stage under the
'transfer' contact rules (the tactile finger may touch only at both ends).
"""

from __future__ import annotations

import numpy as np

from deepmp_edge import safety
from deepmp_edge.core import promp
from deepmp_edge.core.geometry import min_jerk
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import IKError, forward_kinematics, inverse_kinematics
from deepmp_edge.planning.conditioning import condition_on_via_points, prior_covariance
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.patch import tool_points
from deepmp_edge.planning.planner import Plan
from deepmp_edge.safety.robot_geometry import contact_points

__all__ = ["EXACT_STATE", "transfer_trajectory", "high_transfer_trajectory", "plan_transfer", "press_excess"]

#: rad: how closely a transfer ends on the posture it was planned to (its ProMP is conditioned on
#: both contacts with ``EXACT_STATE`` / 100 rad of noise), so the wedge planned from that posture
#: starts where the robot is
EXACT_STATE = 1e-10


def _ramp(u: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 before ``a``, 1 after ``b``, minimum-jerk in between."""
    return min_jerk(np.clip((u - a) / (b - a), 0.0, 1.0))


def transfer_trajectory(q_from: np.ndarray, q_to: np.ndarray, scene, config: PlanningConfig,
                        n_samples: int = 150, lift: float = 0.15, descent_on_goal: bool = False) -> np.ndarray:
    """Joint trajectory between two contacts on the skin: lift off, travel hovering, come down.

    Over the first ``lift`` of the path the finger rises ``hover`` (plus up to 6 cm when the wrist
    turns by up to half a turn, since a turning finger sweeps its body) along the vertical where it
    is; in the middle the contact point travels along the straight plan-view line between the
    two contacts, ``hover`` above the higher of that line and the skin, while the finger's
    orientation turns from the start's to the goal's along the geodesic; over the last ``lift``
    it comes down. So it touches the skin only at both ends (the 'transfer' contact rule) and
    never turns the wrist while touching. 6-DoF IK solves ``transfer_knots`` knots, each seeded
    by the previous one and pulled towards the straight joint path (where the interpolated
    orientation is out of the wrist's reach, position-only IK near the straight joint path: the
    finger is off the skin there, and the safety stage checks it); the joints are linear
    between knots on a uniform phase (the safety stage's retiming sets the time law).
    ``descent_on_goal`` solves the descent's knots from ``q_to`` instead of from the previous
    knot: after a large re-posture the chained knots drift along the arm's self-motion and the
    last knot (``q_to`` exactly) snaps it back while the finger touches the skin; solving the
    descent on the goal's posture moves that snap up to the end of the travel, in free space.

    Returns
    -------
    q : array, shape (n_samples, 7), starting at ``q_from`` and ending at ``q_to``
    """
    import pinocchio as pin

    k = config.transfer_knots
    (p0, r0), (p1, r1) = forward_kinematics(q_from), forward_kinematics(q_to)
    u = np.linspace(0.0, 1.0, k)
    m = _ramp(u, lift, 1.0 - lift)  # travel and turn, while up
    up = _ramp(u, 0.0, lift) * (1.0 - _ramp(u, 1.0 - lift, 1.0))  # 0 at both ends, 1 in the middle
    xy = p0[None, :2] + m[:, None] * (p1[:2] - p0[:2])
    skin = np.asarray(scene.surface_height(xy), dtype=float)
    z_line = p0[2] + m * (p1[2] - p0[2])  # keeps the contacts' own indentation at both ends
    turn = pin.log3(r0.T @ r1)
    # a large turn of the wrist sweeps the finger's body: hover higher (up to 6 cm more for a half turn)
    hover = config.hover + 0.06 * min(1.0, float(np.linalg.norm(turn)) / np.pi)
    z = z_line + up * (np.clip(skin - z_line, 0.0, None) + hover)
    knots = [np.asarray(q_from, dtype=float)]
    for i in range(1, k - 1):
        rot = r0 @ pin.exp3(m[i] * turn)
        p = np.array([xy[i, 0], xy[i, 1], z[i]])
        seed = knots[-1] + (q_to - q_from) * (m[i] - m[i - 1])
        if descent_on_goal and m[i] >= 1.0 - 1e-12:  # see the docstring
            seed = q_to
        try:
            knots.append(inverse_kinematics(p, rotation=rot, q0=seed, rest_gain=config.rest_gain))
        except IKError:  # the interpolated orientation is out of reach: keep the finger's axis only,
            try:  # then only the point, the wrist following the straight joint path (null-space pull)
                knots.append(inverse_kinematics(p, axis=rot[:, 2], q0=seed, rest_gain=config.rest_gain,
                                                max_iter=600))
            except IKError:
                knots.append(inverse_kinematics(p, q0=q_from + m[i] * (q_to - q_from),
                                                rest_gain=config.rest_gain, max_iter=600))
    knots.append(np.asarray(q_to, dtype=float))
    knots = np.array(knots)  # [K, 7]
    s = np.linspace(0.0, k - 1, n_samples)
    return np.column_stack([np.interp(s, np.arange(k), knots[:, j]) for j in range(7)])


def _vertical_knots(q: np.ndarray, height: float, k: int, rest_gain: float) -> np.ndarray:
    """Joints (k, 7) taking the contact frame of posture ``q`` (7,) straight up by ``height``
    (m) at its orientation, in k equal steps from ``q`` itself; each knot is solved by 6-DoF IK
    from the previous one (the elbow stays), by 5-DoF IK (the finger's axis kept) where that
    orientation is out of reach.

    Raises
    ------
    IKError
    """
    p, r = forward_kinematics(q)
    out = [np.asarray(q, dtype=float)]
    for h in np.linspace(0.0, height, k)[1:]:
        target = p + np.array([0.0, 0.0, h])
        try:
            out.append(inverse_kinematics(target, rotation=r, q0=out[-1], rest_gain=rest_gain, max_iter=600))
        except IKError:  # the orientation is out of the wrist's reach up there: keep the finger's axis
            out.append(inverse_kinematics(target, axis=r[:, 2], q0=out[-1], rest_gain=rest_gain, max_iter=600))
    return np.array(out)


def _lowest(scene, q: np.ndarray) -> float:
    """The least height (m) above the scene's skin of the contact point, the hand and the other
    finger over joint path ``q`` (K, 7)."""
    p, r = forward_kinematics(q)
    pts = np.concatenate([p[:, None, :], p[:, None, :] + np.einsum("kij,vj->kvi", r, tool_points())], axis=1)
    return float(np.min(pts[..., 2] - scene.surface_height(pts[..., :2].reshape(-1, 2)).reshape(pts.shape[:2])))


def high_transfer_trajectory(q_from: np.ndarray, q_to: np.ndarray, scene, config: PlanningConfig,
                             n_samples: int = 150, passes: int = 6) -> np.ndarray:
    """A re-posture between two contacts made high above the skin: straight up from ``q_from``
    at its orientation, the joints in a straight line (a minimum-jerk phase) to the posture
    above ``q_to``, straight down onto it.

    :func:`transfer_trajectory` turns the wrist while it travels ``hover`` above the skin, each
    knot solved from the previous one; when the two postures are far apart in joint space (a
    re-posture to another arm configuration: on a development exam joint 2 went from 0.33 to
    -1.45 rad and joint 5 from 0.16 to -1.62) the chain cannot follow and the last knots snap to
    ``q_to``; the ProMP through that snap dipped the finger 15-24 mm into the skin, and the
    safety stage refused it. Here the configuration changes in free space: first
    ``PlanningConfig.repose_height`` up (half that, and so on down to three hovers, where a
    posture does not reach that high straight up), and higher where the straight joint line swings the
    finger, the hand or the other finger lower than ``hover`` above the skin (a wrist turning
    half a turn sweeps the finger's length round; up to ``passes`` tries, each raised by the
    shortfall and 5 mm: on the synthetic dome a re-posture to the other wrist branch needed
    0.3 m). The safety stage checks the result like any other transfer.

    Returns
    -------
    q : array, shape (n_samples, 7), from ``q_from`` to ``q_to``

    Raises
    ------
    IKError : no posture above one of the contacts continues its vertical chain
    """
    k = max(3, config.transfer_knots // 4)
    n_v = n_samples // 4
    n_m = n_samples - 2 * n_v
    s = min_jerk(np.linspace(0.0, 1.0, n_v))  # the vertical parts start and stop smoothly
    m = min_jerk(np.linspace(0.0, 1.0, n_m + 2)[1:-1])[:, None]
    height = config.repose_height
    while True:  # as high as both postures reach straight up, down to three hovers
        try:
            up = _vertical_knots(q_from, height, k, config.rest_gain)  # [k, 7]
            down = _vertical_knots(q_to, height, k, config.rest_gain)[::-1]  # [k, 7], ending on q_to
            break
        except IKError:
            if height / 2 < 3 * config.hover:
                raise
            height /= 2
    for _ in range(passes):
        middle = up[-1] + m * (down[0] - up[-1])
        short = config.hover - _lowest(scene, middle)
        if short <= 0.0:
            break
        try:
            up2 = _vertical_knots(q_from, height + short + 0.005, k, config.rest_gain)
            down2 = _vertical_knots(q_to, height + short + 0.005, k, config.rest_gain)[::-1]
        except IKError:  # no higher: the safety stage judges this one
            break
        height, up, down = height + short + 0.005, up2, down2
    rise = np.column_stack([np.interp(s * (k - 1), np.arange(k), up[:, j]) for j in range(7)])
    fall = np.column_stack([np.interp(s * (k - 1), np.arange(k), down[:, j]) for j in range(7)])
    return np.vstack([rise, middle, fall])


def plan_transfer(q_from: np.ndarray, q_to: np.ndarray, scene, safety_config: safety.SafetyConfig,
                  config: PlanningConfig) -> Plan:
    """A verified geometric segment between two contacts (no model): :func:`transfer_trajectory`,
    then with its descent solved on the goal, then :func:`high_transfer_trajectory`, each only
    when the one before is refused. The first is the ProMP of its path in the wedges' basis; the
    descent on the goal is tried in each of ``PlanningConfig.transfer_basis``'s finer bases, the
    high one in the first of them: where the chained knots snap to the goal posture, 20
    functions ring through the snap (on a development exam the descent-on-goal path came 1.1 mm
    into the skin and its 20-function ProMP 8.5 mm: refused; 25 and 40 functions passed the
    safety stage, 30 missed its retiming's contact-speed check by 0.7 %).

    A transfer lands on the contact it ends at, and lifts off the one it starts at: where it
    passes the safety stage but its contact point presses more than
    ``PlanningConfig.transfer_press_margin`` deeper than at the deeper of its two contacts
    (:func:`press_excess`: the ProMP rounding the bottom of the descent), the next way is tried,
    and should none keep to that the one that dips least is taken.

    A hovering transfer accepted but longer than ``PlanningConfig.slow_transfer`` seconds (a
    re-posture crawling at the contact-speed cap near the skin) is planned high as well, and the
    shorter of the two is kept; a refused high one leaves the hovering one as it was."""
    base = ProMPConfig.for_task("wpp")  # in the wedges' fine basis: 10 functions cannot follow lift-travel-lower
    first, *fine = (base.with_(n_basis=n, width=base.width * ((base.n_basis - 1) / (n - 1)) ** 2)
                    for n in (config.wedge_basis, *config.transfer_basis))
    ways = [(first, lambda: transfer_trajectory(q_from, q_to, scene, config, first.n_samples))]
    ways += [(c, lambda: transfer_trajectory(q_from, q_to, scene, config, first.n_samples, descent_on_goal=True))
             for c in fine]
    high = (fine[0], lambda: high_transfer_trajectory(q_from, q_to, scene, config, first.n_samples))
    refused: Exception | None = None  # the last refusal by the safety stage: what a user is told
    pressing = None  # (excess, candidate, its basis) of the safe one that dips least past its contacts
    at = None  # the way taken, when it keeps to its contacts' press
    for i, (cfg, way) in enumerate([*ways, high]):
        try:
            chosen = _verified(q_from, q_to, scene, safety_config, config, cfg, way)
        except safety.PlanRefused as exc:
            refused = exc
            continue
        except IKError as exc:
            refused = refused or exc
            continue
        excess = press_excess(scene, chosen[0].q)
        if excess <= config.transfer_press_margin:
            at = i
            break
        if pressing is None or excess < pressing[0]:
            pressing = (excess, chosen, cfg)
    else:  # none keeps to its contacts' press: the one that dips least (all passed the safety stage)
        if pressing is None:
            raise refused
        _, chosen, cfg = pressing
    if at is not None and at < len(ways) and chosen[0].duration > config.slow_transfer:  # a hovering one, slow
        try:
            other = _verified(q_from, q_to, scene, safety_config, config, *high)
            if other[0].duration < chosen[0].duration and press_excess(scene, other[0].q) <= config.transfer_press_margin:
                chosen, cfg = other, high[0]
        except (safety.PlanRefused, IKError):
            pass
    safe, cov, back = chosen
    return Plan(task="transfer", model_id="transfer", sha256="", safe=safe, weights=safe.weights, weight_cov=cov,
                promp=cfg, raw_trajectory=back, ood_score=None, ood_threshold=None,
                contact_end=forward_kinematics(safe.q[-1])[0], planning=config.to_dict())


def press_excess(scene, q: np.ndarray) -> float:
    """How much deeper (m) the contact point of joint trajectory ``q`` (K, 7; 1 kHz) presses into
    the scene's skin, along its normal, than at the deeper of its two ends (0 when it is deepest
    there), every 10th sample and the last."""
    d = scene.normal_depth(contact_points(np.vstack([q[::10], q[-1:]])))
    return max(0.0, float(d.max() - max(d[0], d[-1])))


def _verified(q_from: np.ndarray, q_to: np.ndarray, scene, safety_config: safety.SafetyConfig,
              config: PlanningConfig, cfg: ProMPConfig, way) -> tuple:
    """The path ``way()`` (150, 7) as a ProMP in ``cfg`` held exactly at both contacts, through
    the full safety stage: (safe trajectory, weight covariance, the path).

    Raises
    ------
    safety.PlanRefused, IKError
    """
    cov = prior_covariance(None, cfg, config.prior_floor_std, config.prior_length * 10 / cfg.n_basis)
    back = way()
    # the ProMP of the path, held exactly at both contacts (a plain fit would end beside the next one)
    w = condition_on_via_points(promp.trajectory_to_weights(back, cfg), cov, np.array([0.0, 1.0]),
                                np.stack([q_from, q_to]), EXACT_STATE / 100, cfg)
    return safety.make_safe(w, q_from, scene, "transfer", safety_config, promp_config=cfg, weight_cov=cov), cov, back
