"""Conditioning a prediction on the measured via-points: the goal contact, the wedge on the skin.

The numbers (bounds, knots, tilt) are :class:`~deepmp_edge.planning.config.PlanningConfig`'s;
the Gaussian conditioning itself is :mod:`deepmp_edge.planning.conditioning`.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics
from deepmp_edge.planning import patch, surface
from deepmp_edge.planning.conditioning import ConditioningStep, condition_on_via_points, prior_covariance, refine
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.values import ConditioningRefusal, Perception, Prediction
from deepmp_edge.safety.skin import ContactSkin
from deepmp_edge.safety.task import TaskGoal

__all__ = ["condition_rtp", "condition_wpp", "wedge_start_states", "wedge_contacts"]


def wedge_contacts(perception: Perception, skin: np.ndarray, normal: np.ndarray, config: PlanningConfig) -> tuple[np.ndarray, np.ndarray]:
    """A wedge's contact points (K, 3) under the scene's skin points ``skin`` (K, 3) pressed along
    ``normal`` (K, 3), and the skin above them (K, 3).

    The skin is the scene's, except within a centimetre of the nipple, where it is the depth's
    own at full resolution (:mod:`deepmp_edge.planning.relief`: the scene's raster cuts the
    nipple's bump, and a wedge on it would press its first centimetre up to 3 mm deeper than
    planned). There a contact is ``wedge_indentation`` below that skin, and further along the
    normal, by at most ``max_extra_indentation``, where the scene (which the task checks read)
    would put it less than ``min_scene_indentation`` deep: as the reach's nipple contact is made.
    Beside the depth's holes, where the scene reads the skin too high, the skin is the contact
    skin's (:mod:`deepmp_edge.safety.skin`) and a contact no deeper than ``max_hole_indentation``
    in the scene.
    """
    scene, relief, holes = perception.scene, perception.relief, perception.hole_skin
    if holes is not None:  # below the scene's hole fills (safety.skin)
        skin = np.column_stack([skin[:, :2], ContactSkin(scene, holes).surface_height(skin[:, :2], skin[:, 2])])
    if relief is not None:
        skin = np.column_stack([skin[:, :2], relief.blend(skin[:, :2], skin[:, 2])])
    points = skin - config.wedge_indentation * normal
    if relief is not None:
        short = config.min_scene_indentation - scene.normal_depth(points)
        points = points - np.clip(short, 0.0, config.max_extra_indentation)[:, None] * normal
    if holes is not None:  # where the skin is below the scene's: no deeper in the scene than the safety stage allows
        over = scene.normal_depth(points) - config.max_hole_indentation
        points = points + np.clip(over, 0.0, None)[:, None] * normal
    return points, skin


def _goal_state(q_model_end: np.ndarray, contact: surface.Contact, config: PlanningConfig, what: str) -> np.ndarray:
    """IK of the goal contact seeded by the model's q(T) (its wrist branch), with the bounds."""
    p_model = forward_kinematics(q_model_end)[0]
    off = float(np.linalg.norm(p_model - contact.point[0]))
    bound = config.rtp_max_goal_disagreement
    if off > bound:
        raise ConditioningRefusal(
            f"{what}: the model's final contact is {1000 * off:.0f} mm from the measured goal "
            f"(at most {1000 * bound:.0f} mm may be corrected): it does not predict this scene")
    q_goal = surface.contact_state(q_model_end, contact, 0, config.rest_gain)
    move = float(np.max(np.abs(q_goal - q_model_end)))
    if move > config.max_goal_joint_change:
        raise ConditioningRefusal(
            f"{what}: the goal's inverse kinematics moves a joint {move:.2f} rad from the model's final "
            f"posture (at most {config.max_goal_joint_change} rad)")
    return q_goal


def _step(name: str, before: np.ndarray, after: np.ndarray, detail: str) -> ConditioningStep:
    """How far a conditioning step moved the trajectory (T, 7) and its contact point."""
    dj = float(np.max(np.abs(after - before)))
    idx = np.linspace(0, len(before) - 1, 16).astype(int)
    dc = float(np.max(np.linalg.norm(forward_kinematics(after[idx])[0] - forward_kinematics(before[idx])[0], axis=1)))
    return ConditioningStep(name, dj, dc, detail)


def condition_rtp(pred: Prediction, perception: Perception, start: np.ndarray, config: PlanningConfig,
                  cov: np.ndarray) -> tuple[np.ndarray, list[ConditioningStep], TaskGoal]:
    """RTP weights conditioned on q(0) = ``start`` and q(T) = IK of the measured nipple contact."""
    cfg = pred.card.promp
    q_goal = _goal_state(pred.trajectory[-1], perception.nipple_contact, config, "rtp")
    w1 = condition_on_via_points(pred.weights, cov, np.array([0.0, 1.0]), np.stack([start, q_goal]), 1e-5, cfg)
    q0 = promp.weights_to_trajectory(pred.weights, cfg)
    q1 = promp.weights_to_trajectory(w1, cfg)
    steps = [_step("start+goal", q0, q1, f"q(0) = robot state, q(T) = IK of the nipple contact "
                   f"({1000 * np.linalg.norm(forward_kinematics(pred.trajectory[-1])[0] - perception.nipple_contact.point[0]):.1f}"
                   f" mm from the model's)")]
    return w1, steps, TaskGoal("rtp", perception.nipple_contact.point[0]), cfg, cov


def condition_wpp(pred: Prediction, perception: Perception, start: np.ndarray, goal_skin: np.ndarray,
                  config: PlanningConfig, cov: np.ndarray,
                  backward: np.ndarray | None = None) -> tuple[np.ndarray, list[ConditioningStep], TaskGoal]:
    """WPP weights conditioned on the robot's state, the measured wedge end and the skin between.

    The contact path runs on the measured skin from where the robot's finger is (it must be at
    the nipple) to the target's point, paced like the model; IK knots seeded by the model's
    joint increments are the ProMP's via-points. ``backward`` (K, 7), when given, is a chain of
    knots solved backwards from the wedge's end to ``start`` (:func:`wedge_start_states`): where
    the chain solved forwards from ``start`` meets a joint limit, those are the via-points
    instead (the arm's self-motion differs going the other way; on development scenes with the
    phantom near the robot's base the forward chain failed from a posture the backward one had
    reached).
    """
    cfg = pred.card.promp
    scene = perception.scene
    p_start = forward_kinematics(start)[0]
    off = float(np.linalg.norm(p_start - perception.nipple_contact.point[0]))
    if off > config.wpp_max_start_offset:
        raise ConditioningRefusal(
            f"wpp: the robot's finger is {1000 * off:.0f} mm from the nipple contact (a wedge path starts "
            f"there; at most {1000 * config.wpp_max_start_offset:.0f} mm): reach the nipple first (task rtp)")
    end = surface.skin_contact(scene, goal_skin[None, :2], config.wedge_indentation, config.normal_span)
    # what the model is trusted for here is the motion: its displacement from its own start must
    # match the measured wedge (its absolute start is conditioned away: q(0) = the robot's state)
    p_model = forward_kinematics(pred.trajectory[[0, -1]])[0]
    moved, wedge = p_model[1] - p_model[0], end.point[0] - perception.nipple_contact.point[0]
    off_m = float(np.linalg.norm(moved[:2] - wedge[:2]))
    if off_m > config.wpp_max_motion_disagreement:
        raise ConditioningRefusal(
            f"wpp: the model's wedge ({1000 * np.linalg.norm(moved[:2]):.0f} mm towards "
            f"{np.degrees(np.arctan2(moved[1], moved[0])):+.0f} deg) is {1000 * off_m:.0f} mm from the measured one "
            f"({1000 * np.linalg.norm(wedge[:2]):.0f} mm towards {np.degrees(np.arctan2(wedge[1], wedge[0])):+.0f} deg;"
            f" at most {1000 * config.wpp_max_motion_disagreement:.0f} mm): it does not predict this wedge")
    n_t = len(pred.trajectory)
    idx = unique_sorted(np.round(np.linspace(0, n_t - 1, config.wedge_knots)).astype(int))
    z = promp.phase(n_t)[idx]
    model_xy = forward_kinematics(pred.trajectory[idx])[0][:, :2]
    # the path runs to the skin point above the goal (pressing it along the normal moves it a
    # little inwards once, at the last knot; not twice)
    xy, clipped = surface.wedge_line(p_start[:2], end.skin[0, :2], model_xy, config.max_lateral)
    measured = surface.skin_contact(scene, xy, config.wedge_indentation, config.normal_span)
    axis0 = -forward_kinematics(start)[1][:, 2]  # the finger's axis where the robot is
    normal = surface.cap_tilt(surface.smooth_normals(measured.normal, first=axis0), config.max_finger_tilt)
    points, skin = wedge_contacts(perception, measured.skin, normal, config)
    contact = surface.Contact(point=np.vstack([p_start, points[1:]]), normal=normal, skin=skin)
    rotations = surface.wedge_rotations(forward_kinematics(start)[1], normal, end.point[0, :2] - p_start[:2])
    # the start is the robot's state: its lift is 0
    roll, lift = patch.tool_roll(scene, contact.point, rotations, config.tool_margin, config.max_tool_roll,
                                   config.max_patch_depth, config.max_roll_patch_depth)
    if np.any(roll):
        rotations = patch.roll_about_axis(rotations, roll)
    contact = surface.Contact(point=contact.point - lift[:, None] * rotations[:, :, 2], normal=normal, skin=skin)
    how = ""
    try:
        knots = surface.surface_knots(start, contact, rotations, config.rest_gain)
    except IKError:
        if backward is None or len(backward) != len(contact.point) or np.max(np.abs(backward[0] - start)) > 1e-9:
            raise
        knots = np.array(backward, dtype=float)
        knots[0] = start  # the transfer ends there within 1e-12 rad: the wedge starts at the robot's state
        how = " (the chain solved backwards from the end: forwards it meets a joint limit)"
    mean_f, cov_f, fine = refine(pred.weights, cov, cfg, config.wedge_basis)
    floor = prior_covariance(None, fine, config.prior_floor_std, config.prior_length * 10 / config.wedge_basis)
    w1 = condition_on_via_points(mean_f, cov_f + floor, z, knots,
                                 np.r_[1e-5, np.full(len(z) - 2, config.via_std), 1e-5], fine)
    q0 = promp.weights_to_trajectory(pred.weights, cfg)
    q1 = promp.weights_to_trajectory(w1, fine)
    steps = [_step("surface", q0, q1, f"{len(z)} contact via-points on the measured skin from the robot's "
                   f"state to the wedge end{how}; the model's motion is {1000 * off_m:.0f} mm from the measured wedge; "
                   f"sideways deviation clipped by {1000 * clipped:.1f} mm; contacts eased back by up to "
                   f"{1000 * lift.max():.1f} mm where the patch would press the skin deeper than "
                   f"{1000 * config.max_patch_depth:.0f} mm (the nipple's bump under its edge)"
                   + (f"; the hand rolled about the finger by {np.degrees(roll[-1]):+.0f} deg at the end, keeping the "
                      f"other finger {1000 * config.tool_margin:.0f} mm off the skin" if np.any(roll) else ""))]
    return w1, steps, TaskGoal("wpp", end.point[0], start=p_start), fine, cov_f + floor


def _wrist_flipped(q: np.ndarray) -> np.ndarray:
    """The other wrist solution near ``q`` (7,): joints 5 and 7 half a turn round, joint 6
    mirrored, which keeps the hand's pose (exactly for a spherical wrist, nearly for the
    Panda's) with joint 6 on the other side of its lower limit: a wedge whose finger must tilt
    past the wrist's straight position is reachable only on that branch."""
    f = np.array(q, dtype=float)
    f[4] += -np.pi if f[4] > 0 else np.pi
    f[5] = -f[5]
    f[6] += -np.pi if f[6] > 0 else np.pi
    return f


def wedge_start_states(pred: Prediction, perception: Perception, goal_skin: np.ndarray,
                       config: PlanningConfig, extra_seeds: int = 16):
    """Postures at the nipple, best first, from which wedge ``goal_skin`` may be followed: each
    ``(q, knots)``, the posture (7,) and the chain (K, 7) from it to the wedge's end, solved
    backwards (reversed here, so ``knots[0]`` is ``q``).

    Solved backwards: the wedge's end posture by IK from the model's own q(T) (its wrist
    branch), from its wrist-flipped twin (:func:`_wrist_flipped`) and from a fixed set of seeds
    around HOME, then the contact chain from the end back to the nipple. An exam transfers the
    robot to such a posture (lifting off the nipple and coming down again) when the wedge cannot
    be followed from where it is; the forward chain from it can still fail (the arm's
    self-motion differs going the other way), hence more than one. Postures within 0.3 rad of
    one already given are skipped.
    """
    scene = perception.scene
    p0 = perception.nipple_contact.point[0]
    end = surface.skin_contact(scene, goal_skin[None, :2], config.wedge_indentation, config.normal_span).point[0]
    d = end[:2] - p0[:2]
    xy = p0[:2] + np.linspace(0.0, 1.0, config.wedge_knots)[:, None] * d
    measured = surface.skin_contact(scene, xy, config.wedge_indentation, config.normal_span)
    normal = surface.cap_tilt(surface.smooth_normals(measured.normal), config.max_finger_tilt)
    points, skin = wedge_contacts(perception, measured.skin, normal, config)
    points[0] = p0
    back = surface.Contact(point=points[::-1], normal=normal[::-1], skin=skin[::-1])
    rng = np.random.default_rng(7919)
    seeds = [pred.trajectory[-1], _wrist_flipped(pred.trajectory[-1])] + [HOME + rng.normal(0.0, 0.6, 7)
                                                                         for _ in range(extra_seeds)]
    given: list[np.ndarray] = []
    for seed in seeds:
        z = -normal[-1]
        y = surface.level_y(d, forward_kinematics(np.clip(seed, -2.8, 2.8))[1][:, 1])
        y = y - (y @ z) * z
        y /= np.linalg.norm(y)
        r_end = np.column_stack([np.cross(y, z), y, z])
        try:
            q_end = inverse_kinematics(points[-1], rotation=r_end, q0=seed, rest_gain=config.rest_gain)
            rots = surface.wedge_rotations(r_end, back.normal, -d)
            lift = patch.patch_lift(scene, back.point, rots, config.max_patch_depth)
            lift[-1] = 0.0  # the nipple contact the robot is pressed to
            eased = surface.Contact(point=back.point - lift[:, None] * rots[:, :, 2], normal=back.normal, skin=back.skin)
            chain = surface.surface_knots(q_end, eased, rots, config.rest_gain)
            q = chain[-1]
        except IKError:
            continue
        if all(np.max(np.abs(q - g)) > 0.3 for g in given):
            given.append(q)
            yield q, chain[::-1].copy()
