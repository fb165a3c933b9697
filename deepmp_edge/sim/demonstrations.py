"""Synthetic demonstrations: reach-to-palpate (RTP) and wedge palpation paths (WPP).

Both are joint-space trajectories of the 7 arm joints, recorded at a random rate, built the same
way: a Cartesian guide path of the tactile contact point (with the contact z axis along a
guide direction) is sampled at knots, each knot is solved with :func:`robot.inverse_kinematics`
warm-started from the previous knot (one consistent IK branch), the joint knots are joined by a
natural cubic spline in path length, and the spline is timed by a (warped) minimum-jerk profile
so every demonstration starts and stops at rest.

RTP (home -> nipple, or home -> base-plate corner for RTP-RGB)
    The guide is a cubic Bezier from the home contact point to a pre-contact point a few
    centimetres above the target along the surface normal (a random first control point shapes
    the path; the second lies on the normal so the hand arrives from above), then a straight
    approach along the normal to the contact point. The contact point misses the landmark by a
    lateral error (sd 1.2 mm, at most 3 mm) and is pressed 2-3 mm into the surface; the contact
    z axis ends at minus the surface normal. 120-260 samples at 30-60 Hz. Small smooth joint
    noise (about 1 mrad, zero at both ends) adds human variability.
WPP (nipple -> edge)
    The guide runs radially from the nipple at a path's angle (plus a trial's angle error), with
    a slight lateral bow, on the surface pressed 2-4 mm in, the contact z axis along minus the
    normal, to a terminal point near :func:`wpp_end_radius` (where the skin is
    :data:`WPP_END_HEIGHT` high, at least 1 cm inside the dome's edge; trial-to-trial sd 4 mm).
    100-220 samples at 30-60 Hz.

The rate is lowered (the motion slowed) where a joint would exceed half its velocity limit.

Every trajectory is checked before it is returned: inside the joint limits by
:data:`~deepmp_edge.sim.teacher.JOINT_MARGIN`, contact point never below the surface by more
than the indentation, hand above the surface; a failing draw is redrawn. The shared machinery
(spline, timing, noise, checks, :class:`~deepmp_edge.sim.teacher.Demo`) is in
:mod:`deepmp_edge.sim.teacher`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core import tasks as _tasks
from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics
from deepmp_edge.sim.phantom import Phantom, edge_distance, patch_normal, surface_height, surface_point
from deepmp_edge.sim.teacher import (
    JOINT_MARGIN,
    Demo,
    DemoError,
    arc_param,
    check_demo,
    cone_axis,
    elbow_drift,
    joint_noise,
    natural_spline,
    robot_side,
    slerp_axis,
    slow_down,
    solve_knots,
    timing,
)

__all__ = [
    "Region",
    "RTP_REGIONS",
    "WPP_ANGLES",
    "WPP_CONFIGURATIONS",
    "WPP_END_HEIGHT",
    "WPP_EDGE_HEIGHT",
    "WPP_MAX_TILT_DEG",
    "wpp_end_radius",
    "reach_end_posture",
    "rtp_demo",
    "wpp_demo",
    "wpp_phantom",
]

#: Null-space pull of the reach's IK towards its (drifted) seed: the teacher's elbow and wrist stay
#: where they were held instead of wherever damped least squares happens to leave them.
REST_GAIN = 0.5


@dataclass(frozen=True)
class Region:
    """A circular area of the table where the phantom (its nipple) is placed uniformly."""

    name: str
    centre: tuple[float, float]
    radius: float
    count: int


#: RTP-RGBD regions of the phantom centre, base frame (the reference's RTP-RGB circles) and
#: the paper's sample counts (545 in all).
RTP_REGIONS: dict[str, Region] = {
    "A": Region("A", (0.425, -0.03), 0.07, 292),
    "B": Region("B", (0.55, 0.08), 0.05, 128),
    "C": Region("C", (0.55, -0.10), 0.04, 73),
    "D": Region("D", (0.40, -0.23), 0.07, 52),
}

#: Directions of the 7 wedge paths in the phantom frame: defined once, in deepmp_edge.core.tasks.
WPP_ANGLES = _tasks.WPP_ANGLES

#: Phantom poses (x, y, yaw) of the WPP configurations I-IV on the table. The yaws are near
#: multiples of 2 pi / 7 so that no wedge path points straight at the robot (a path towards
#: the base needs the finger tilted away from it, at the edge of the wrist's joint range).
WPP_CONFIGURATIONS: dict[str, tuple[float, float, float]] = {
    "I": (0.45, -0.05, 0.0),
    "II": (0.55, 0.04, 0.90),
    "III": (0.42, 0.08, -0.90),
    "IV": (0.53, -0.13, 1.80),
}


def wpp_phantom(configuration: str) -> Phantom:
    """The phantom of WPP configuration ``'I'`` .. ``'IV'``."""
    try:
        x, y, yaw = WPP_CONFIGURATIONS[configuration]
    except KeyError:
        raise ValueError(f"configuration: expected one of {list(WPP_CONFIGURATIONS)}, got {configuration!r}") from None
    return Phantom(x, y, yaw)


_REACH_CACHE: dict[tuple, np.ndarray] = {}


def reach_end_posture(phantom: Phantom, landmark: str = "nipple") -> np.ndarray:
    """Joint posture (7,) where the nominal reach ends: the contact point 3 mm into the landmark
    (nipple, or the base plate's corner), the finger along minus the surface normal, solved from
    a pre-contact pose 4 cm above it that is itself solved from :data:`HOME`. Every RTP
    demonstration of the scene is seeded here (the teacher's elbow drifts about it) and WPP
    trials start here, so a wedge path continues the reach. Cached per phantom."""
    key = (landmark, *sorted((k, str(v)) for k, v in phantom.to_dict().items()))
    if key in _REACH_CACHE:
        return _REACH_CACHE[key]
    if landmark == "nipple":
        n = patch_normal(phantom, phantom.x, phantom.y)
        contact = surface_point(phantom, phantom.x, phantom.y) - n * 3e-3
    else:
        n = np.array([0.0, 0.0, 1.0])
        contact = phantom.corners()[0] - n * 3e-3
    q_pre = inverse_kinematics(contact + n * 0.04, axis=-n, q0=HOME, margin=JOINT_MARGIN)
    q = inverse_kinematics(contact, axis=-n, q0=q_pre, margin=JOINT_MARGIN)
    q.setflags(write=False)
    if len(_REACH_CACHE) > 256:
        _REACH_CACHE.clear()
    _REACH_CACHE[key] = q
    return q


def rtp_demo(
    phantom: Phantom,
    rng: np.random.Generator,
    landmark: str = "nipple",
    *,
    n_range: tuple[int, int] = (120, 260),
    max_tries: int = 12,
) -> Demo:
    """A reach-to-palpate demonstration from :data:`HOME` to the phantom's landmark.

    The path's shape follows from the scene: a cubic Bezier from the home contact point that
    bows towards the robot's side of the target and descends onto a pre-contact point above the
    landmark, clearing the phantom's top by 5-8 cm on the way, then a straight approach along
    the finger. The teacher's variability: lateral miss (sd 1.2 mm, at most 3 mm), indentation
    1.5-3.5 mm, the finger tilted within a cone about the surface normal (sd 1.5 degrees, at
    most 4: the wrist is near-redundant there, 3 degrees of tilt move joints 5 and 6 by ~0.1 rad), elbow/wrist drift along the arm's self-motion, a speed profile with a time warp and, in
    half the demonstrations, a dwell (slow-down) above the target before the final approach.

    Parameters
    ----------
    phantom : Phantom
    rng : numpy Generator
    landmark : {'nipple', 'corner'}
        The nipple apex (RTP-RGBD), or the base plate's (+x, +y) corner in the phantom frame
        (RTP-RGB; the phantom needs ``base_half``).
    n_range : (int, int)
        Inclusive range of the number of samples.

    Raises
    ------
    DemoError
        When ``max_tries`` draws all failed (IK or checks).
    """
    if landmark == "nipple":
        target = phantom.nipple
    elif landmark == "corner":
        target = phantom.corners()[0]
    else:
        raise ValueError(f"landmark: expected 'nipple' or 'corner', got {landmark!r}")
    p_home, r_home = forward_kinematics(HOME)
    axis_home = r_home[:, 2]
    side = robot_side(target)
    reason = "no attempt"
    for _ in range(max_tries):
        err = rng.normal(0.0, 1.2e-3, 2)
        if np.linalg.norm(err) > 3e-3:
            err *= 3e-3 / np.linalg.norm(err)
        indent = rng.uniform(1.5e-3, 3.5e-3)
        if landmark == "nipple":
            xy = target[:2] + err
            n = patch_normal(phantom, xy[0], xy[1])
            contact = surface_point(phantom, xy[0], xy[1]) - n * indent
        else:
            n = np.array([0.0, 0.0, 1.0])
            contact = np.array([target[0] + err[0], target[1] + err[1], target[2] - indent])
        f_up, tilt = cone_axis(rng, n, 4.0, 1.5)  # the finger's direction (pointing out of the skin)
        pre = contact + f_up * rng.uniform(0.025, 0.045)
        clear = phantom.top + rng.uniform(0.05, 0.08)
        # the Bezier's second control point: above the pre-contact pose, back towards the robot
        c2 = pre + f_up * rng.uniform(0.05, 0.09) + side * rng.uniform(0.03, 0.07)
        c2[2] = max(c2[2], clear)
        c1 = p_home + (pre - p_home) * rng.uniform(0.25, 0.4) + side * rng.uniform(0.0, 0.04)
        c1 = c1 + np.array([*rng.normal(0.0, 0.01, 2), rng.uniform(0.0, 0.03)])
        c1[2] = max(c1[2], clear)
        u = np.linspace(0.0, 1.0, 15)[:, None]
        bez = (1 - u) ** 3 * p_home + 3 * (1 - u) ** 2 * u * c1 + 3 * (1 - u) * u**2 * c2 + u**3 * pre
        line = pre + (contact - pre) * np.linspace(0.0, 1.0, 6)[1:, None]
        pts = np.concatenate([bez, line])
        axes = np.array([slerp_axis(axis_home, -f_up, float(min(1.0, 1.6 * ui))) for ui in u[:, 0]]
                        + [-f_up] * len(line))
        drift = elbow_drift(rng)
        try:
            # seeded at the scene's nominal reach posture (plus the teacher's drift): the arm's
            # self-motion stays where the teacher holds it instead of where damped least squares
            # from HOME happens to leave it (the wrist is near-redundant there, joints 5 and 7)
            q_nom = reach_end_posture(phantom, landmark)
            q_pre = inverse_kinematics(pre, axis=-f_up, q0=q_nom + drift, margin=JOINT_MARGIN,
                                       rest_gain=REST_GAIN, max_iter=600)
            seeds = HOME + np.minimum(1.0, arc_param(bez)[1:, None] * 1.0) * (q_pre - HOME)
            knots = np.array([inverse_kinematics(p, axis=ax, q0=sd, margin=JOINT_MARGIN)
                              for p, ax, sd in zip(bez[1:-1], axes[1:len(bez) - 1], seeds[:-1])])
            knots = np.concatenate([knots, solve_knots(pts[len(bez) - 1:], axes[len(bez) - 1:], q_pre)])
        except IKError as exc:
            reason = f"IK: {exc}"
            continue
        if np.max(np.abs(np.diff(np.concatenate([HOME[None], knots]), axis=0))) > 0.5:
            reason = "IK branch jump"
            continue
        knots = np.concatenate([HOME[None], knots])
        arc = arc_param(pts, knots)
        s, time, rate, pause = timing(rng, n_range, pause_at=float(arc[len(bez)]), p_pause=0.5)
        q = natural_spline(arc, knots, s)
        tau = np.linspace(0.0, 1.0, len(s))
        q = q + joint_noise(rng, tau, 1e-3)
        q[0], q[-1] = HOME, knots[-1]
        time, rate = slow_down(q, rate)
        reason = check_demo(q, phantom, indent, rate)
        if reason is not None:
            continue
        p_end, r_end = forward_kinematics(q[-1])
        info = {"finger_tilt_deg": round(tilt, 4), "dwell_depth": round(pause, 4),
                "elbow_drift": np.round(drift[[2, 4, 6]], 6).tolist(), "approach_side": np.round(side[:2], 6).tolist()}
        return Demo(q=q, time=time, contact_position=p_end, contact_axis=r_end[:, 2], target=target,
                    start=p_home, indentation=float(indent), rate_hz=rate, info=info)
    raise DemoError(f"rtp_demo: no valid demonstration in {max_tries} draws (last: {reason})")


#: Wedge paths of the 1.x generator ended where the skin is still this high above the phantom's
#: support (metres; defined once, in deepmp_edge.core.tasks). The committed zoo models were trained
#: on such paths and the planner's wedge targets use this rule; generator 2.0 runs to
#: :data:`WPP_EDGE_HEIGHT`.
WPP_END_HEIGHT = _tasks.WPP_END_HEIGHT
#: Generator 2.0's wedge paths run towards the phantom's edge as far as the safety stage lets a
#: plan go: the outermost point where the skin is this high above the support. Measured on 16
#: demonstrations (4 configurations x 4 paths, training-domain phantoms) through
#: ``safety.make_safe``: ending 18 mm high, 2/16 pass (the 2 cm tactile patch and the gripper
#: fingers come within the table clearances of ``safety/defaults.json``); 22 mm, 7-8/16; 26 mm
#: with the finger following the normal up to 35-45 degrees, 14/16 (a cap of 25-35: 9/16). Going
#: to the rim (4 mm) needs a smaller patch or other clearances.
WPP_EDGE_HEIGHT = 0.026
#: Most a teacher tilts the palpating finger from the vertical on the dome's steep flank
#: (degrees; drawn per trial between 35 and this).
WPP_MAX_TILT_DEG = 45.0


def wpp_end_radius(phantom: Phantom, theta: float, end_height: float = WPP_END_HEIGHT, inside: float = 0.010) -> float:
    """Distance from the nipple along ``theta`` where a wedge path ends, metres.

    The outermost point whose skin is ``end_height`` above the support, and never less than
    ``inside`` inside the edge (bisection on the height, which falls monotonically outwards).
    """
    edge = float(edge_distance(phantom, np.array(theta)))
    d = np.array([np.cos(theta), np.sin(theta)])

    def height(r: float) -> float:
        x, y = phantom.nipple[:2] + r * d
        return float(surface_height(phantom, np.asarray(x), np.asarray(y))) - phantom.base_top

    lo, hi = 0.0, edge - inside
    if height(hi) >= end_height:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if height(mid) >= end_height else (lo, mid)
    return lo


def _capped(n: np.ndarray, max_tilt: float) -> np.ndarray:
    """Normals (K, 3) tilted back towards the vertical to at most ``max_tilt`` rad."""
    tilt = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    horiz = n[:, :2] / np.maximum(np.linalg.norm(n[:, :2], axis=1, keepdims=True), 1e-12)
    t = np.minimum(tilt, max_tilt)
    return np.column_stack([horiz * np.sin(t)[:, None], np.cos(t)])


def _radial_knots(phantom: Phantom, theta: float, rho_end: float, k: int, indent: np.ndarray,
                  start_xy: np.ndarray, bow: float, max_tilt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact points (k, 3), finger axes (k, 3) and surface points (k, 3) of a radial surface path
    (pressed ``indent`` along the normal, the finger along the normal capped at ``max_tilt``)."""
    d = np.array([np.cos(theta), np.sin(theta)])
    perp = np.array([-d[1], d[0]])
    r = np.linspace(0.0, rho_end, k)
    xy = start_xy + r[:, None] * d + (bow * np.sin(np.pi * r / rho_end))[:, None] * perp
    n = patch_normal(phantom, xy[:, 0], xy[:, 1])
    surf = np.column_stack([xy, surface_height(phantom, xy[:, 0], xy[:, 1])])
    return surf - n * indent[:, None], -_capped(n, max_tilt), surf


_WPP_KNOTS = 26


def wpp_demo(
    phantom: Phantom,
    path: int,
    rng: np.random.Generator,
    *,
    n_range: tuple[int, int] = (100, 220),
    max_tries: int = 20,
) -> Demo:
    """A wedge palpation path: from the nipple radially along the surface to the phantom's edge.

    It starts from :func:`reach_end_posture` (where the reach ended; the teacher's elbow may
    drift a little) and follows the surface, every knot warm-started from the previous one, to
    near :func:`wpp_end_radius` with ``end_height=WPP_EDGE_HEIGHT`` (trial-to-trial sd 4 mm,
    direction sd 2 degrees, a slight lateral bow), pressed 2-4 mm in with a varying profile, the
    finger following the normal up to a tilt of 35-45 degrees, with a dwell (feeling a spot) in
    30 % of the trials.

    Parameters
    ----------
    phantom : Phantom
    path : int
        Wedge path 1..7 (direction ``phantom.yaw + WPP_ANGLES[path - 1]``).
    rng : numpy Generator

    Raises
    ------
    DemoError
        When ``max_tries`` draws all failed.
    """
    if not (isinstance(path, (int, np.integer)) and 1 <= path <= 7):
        raise ValueError(f"path: expected an integer 1..7, got {path!r}")
    try:
        q_reach = reach_end_posture(phantom)
    except IKError as exc:
        raise DemoError(f"wpp_demo: the reach onto the nipple has no IK solution ({exc})") from None
    reason = "no attempt"
    for attempt in range(max_tries):
        theta = phantom.yaw + WPP_ANGLES[path - 1] + rng.normal(0.0, np.radians(2.0))
        end = wpp_end_radius(phantom, theta, WPP_EDGE_HEIGHT)
        rho_end = float(np.clip(end + rng.normal(0.0, 0.004), end - 0.010, end + 0.003))
        start_xy = phantom.nipple[:2] + rng.normal(0.0, 0.8e-3, 2)
        k = _WPP_KNOTS
        r = np.linspace(0.0, 1.0, k)
        d0, d1 = rng.uniform(2e-3, 4e-3, 2)
        indent = d0 + (d1 - d0) * r + rng.uniform(-0.3e-3, 0.3e-3) * np.sin(2 * np.pi * r)
        # a teacher whose finger cannot follow the flank (the wrist at its range) tilts it less
        max_tilt = np.radians(max(8.0, rng.uniform(35.0, WPP_MAX_TILT_DEG) - 5.0 * attempt))
        pts, axes, surf = _radial_knots(phantom, theta, rho_end, k, indent, start_xy, rng.normal(0.0, 2e-3), max_tilt)
        drift = elbow_drift(rng, 0.5)
        try:
            knots = np.empty((k, 7))
            knots[0] = inverse_kinematics(pts[0], axis=axes[0], q0=q_reach + drift, margin=JOINT_MARGIN)
            for i in range(1, k):
                try:
                    knots[i] = inverse_kinematics(pts[i], axis=axes[i], q0=knots[i - 1], margin=JOINT_MARGIN,
                                                  rest_gain=0.5)
                except IKError:
                    knots[i] = inverse_kinematics(pts[i], axis=axes[i], q0=knots[i - 1], margin=JOINT_MARGIN,
                                                  max_iter=600)
        except IKError as exc:
            reason = f"IK: {exc}"
            continue
        if np.max(np.abs(np.diff(knots, axis=0))) > 0.35:
            reason = "IK branch jump"
            continue
        arc = arc_param(pts, knots)
        s, time, rate, pause = timing(rng, n_range, pause_at=float(rng.uniform(0.3, 0.7)), p_pause=0.3)
        q = natural_spline(arc, knots, s)
        tau = np.linspace(0.0, 1.0, len(s))
        q = q + joint_noise(rng, tau, 3e-4)
        q[0], q[-1] = knots[0], knots[-1]
        time, rate = slow_down(q, rate)
        reason = check_demo(q, phantom, float(max(d0, d1)) + 0.5e-3, rate)
        if reason is not None:
            continue
        p0, _ = forward_kinematics(q[0])
        p_end, r_end = forward_kinematics(q[-1])
        info = {"max_tilt_deg": round(float(np.degrees(max_tilt)), 4), "dwell_depth": round(pause, 4),
                "elbow_drift": np.round(drift[[2, 4, 6]], 6).tolist(), "end_height_m": WPP_EDGE_HEIGHT,
                "start_deviation_rad": round(float(np.max(np.abs(q[0] - q_reach))), 6)}
        return Demo(q=q, time=time, contact_position=p_end, contact_axis=r_end[:, 2], target=surf[-1],
                    start=p0, indentation=float(indent[-1]), rate_hz=rate, info=info)
    raise DemoError(f"wpp_demo: no valid demonstration of path {path} in {max_tries} draws (last: {reason})")
