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
:data:`JOINT_MARGIN`, contact point never below the surface by more than the indentation, hand
above the surface; a failing draw is redrawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core import tasks as _tasks
from deepmp_edge.core.geometry import min_jerk
from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics, load_panda
from deepmp_edge.sim.phantom import Phantom, edge_distance, patch_normal, surface_height, surface_point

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
    "JOINT_MARGIN",
    "Demo",
    "DemoError",
    "rtp_demo",
    "wpp_demo",
    "wpp_phantom",
]

#: Every demonstration stays this far (rad) inside the position limits.
JOINT_MARGIN = 0.05
#: Hand origin (``panda_hand``) clearance above the scene's surface, metres.
HAND_CLEARANCE = 0.03
#: Link origins (``panda_link4`` .. ``panda_link7``) clearance above the scene's surface, metres.
LINK_CLEARANCE = 0.05
#: Null-space pull of the reach's IK towards its (drifted) seed: the teacher's elbow and wrist stay
#: where they were held instead of wherever damped least squares happens to leave them.
REST_GAIN = 0.5
#: Amplitude of the demonstrations' monotone time warp (speed profile; 0.25 in generator 1.x).
TIME_WARP = 0.12
#: Demonstrations move no joint faster than this fraction of its velocity limit.
VELOCITY_FRACTION = 0.5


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


class DemoError(RuntimeError):
    """No valid demonstration could be drawn (IK failed or the checks kept failing)."""


@dataclass(frozen=True)
class Demo:
    """One demonstration.

    Attributes
    ----------
    q : array, shape (T, 7)
        Joint positions, rad.
    time : array, shape (T,)
        Seconds from the start (uniform, ``1 / rate_hz`` apart).
    contact_position : array, shape (3,)
        Where the tactile contact point ends (FK of ``q[-1]``), base frame.
    contact_axis : array, shape (3,)
        The contact frame's z axis at the end (minus the surface normal there).
    target : array, shape (3,)
        The landmark demonstrated: the nipple apex (RTP), the base-plate corner (RTP-RGB) or the
        terminal surface point (WPP).
    start : array, shape (3,)
        Where the contact point starts (home contact point, or the nipple contact for WPP).
    indentation : float
        Depth of the final contact below the surface, metres.
    rate_hz : float
    info : dict
        What this demonstration's teacher did (finger tilt, elbow drift, pause), for the meta.
    """

    q: np.ndarray
    time: np.ndarray
    contact_position: np.ndarray
    contact_axis: np.ndarray
    target: np.ndarray
    start: np.ndarray
    indentation: float
    rate_hz: float
    info: dict = field(default_factory=dict)

    @property
    def contact_error(self) -> float:
        """Distance from the final contact point to the target, metres."""
        return float(np.linalg.norm(self.contact_position - self.target))


def wpp_phantom(configuration: str) -> Phantom:
    """The phantom of WPP configuration ``'I'`` .. ``'IV'``."""
    try:
        x, y, yaw = WPP_CONFIGURATIONS[configuration]
    except KeyError:
        raise ValueError(f"configuration: expected one of {list(WPP_CONFIGURATIONS)}, got {configuration!r}") from None
    return Phantom(x, y, yaw)


def _natural_spline(x: np.ndarray, y: np.ndarray, xe: np.ndarray) -> np.ndarray:
    """Natural cubic spline through (x (K,), y (K, D)) evaluated at xe (M,) -> (M, D)."""
    k = len(x)
    hseg = np.diff(x)
    a = np.zeros((k, k))
    rhs = np.zeros((k, y.shape[1]))
    a[0, 0] = a[-1, -1] = 1.0
    for i in range(1, k - 1):
        a[i, i - 1], a[i, i], a[i, i + 1] = hseg[i - 1], 2 * (hseg[i - 1] + hseg[i]), hseg[i]
        rhs[i] = 6 * ((y[i + 1] - y[i]) / hseg[i] - (y[i] - y[i - 1]) / hseg[i - 1])
    m = np.linalg.solve(a, rhs)  # second derivatives at the knots
    j = np.clip(np.searchsorted(x, xe, side="right") - 1, 0, k - 2)
    hj = hseg[j][:, None]
    t0 = (x[j + 1][:, None] - xe[:, None])
    t1 = (xe[:, None] - x[j][:, None])
    return (m[j] * t0**3 + m[j + 1] * t1**3) / (6 * hj) + (y[j] / hj - m[j] * hj / 6) * t0 + (
        y[j + 1] / hj - m[j + 1] * hj / 6) * t1


def _slerp_axis(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    ang = np.arccos(np.clip(a @ b, -1.0, 1.0))
    if ang < 1e-9:
        return a
    return (np.sin((1 - u) * ang) * a + np.sin(u * ang) * b) / np.sin(ang)


def _solve_knots(points: np.ndarray, axes: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """IK at every knot, each warm-started from the previous solution: (K, 3), (K, 3) -> (K, 7)."""
    out = np.empty((len(points), 7))
    q = q_seed
    for i, (p, ax) in enumerate(zip(points, axes)):
        q = inverse_kinematics(p, axis=ax, q0=q, margin=JOINT_MARGIN)
        out[i] = q
    return out


def _timing(rng: np.random.Generator, n_range: tuple[int, int], pause_at: float | None = None,
            p_pause: float = 0.0) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Sample count, rate and a warped minimum-jerk phase s(t).

    With probability ``p_pause`` the teacher dwells near phase ``pause_at``: the time warp's rate
    dips smoothly (Gaussian, width 4-6 % of the duration) to 40-70 % of its mean, so the motion
    slows down there (a hover or a feel) without a kink a ProMP could not follow.

    Returns (s (T,), time (T,), rate, depth of the dwell in [0, 1] (0 without one)).
    """
    n = int(rng.integers(n_range[0], n_range[1] + 1))
    rate = float(rng.uniform(30.0, 60.0))
    tau = np.linspace(0.0, 1.0, n)
    a = rng.uniform(-TIME_WARP, TIME_WARP)  # monotone time warp: w' = 1 + a cos(2 pi tau) > 0
    warp = tau + a * np.sin(2 * np.pi * tau) / (2 * np.pi)
    if pause_at is None or not (rng.random() < p_pause):
        return min_jerk(warp), np.arange(n) / rate, rate, 0.0
    fine = np.linspace(0.0, 1.0, 2001)
    tp = float(np.interp(pause_at, min_jerk(fine), fine))  # warp value where s = pause_at
    depth = float(rng.uniform(0.3, 0.6))
    width = float(rng.uniform(0.04, 0.06))
    # a second warp u(w) whose rate dips at w = tp: u' = 1 - depth exp(-(w - tp)^2 / 2 width^2), rescaled
    rate_u = 1.0 - depth * np.exp(-0.5 * ((fine - tp) / width) ** 2)
    u = np.concatenate([[0.0], np.cumsum(0.5 * (rate_u[1:] + rate_u[:-1]) * np.diff(fine))])
    u /= u[-1]
    # time runs at the dipped rate: the phase w(t) is the inverse of u
    w = np.interp(warp, u, fine)
    return min_jerk(w), np.arange(n) / rate, rate, depth


def _joint_noise(rng: np.random.Generator, tau: np.ndarray, amplitude: float) -> np.ndarray:
    """Smooth joint perturbation (T, 7), zero in value and slope at both ends."""
    k = np.arange(1, 4)
    coef = rng.normal(0.0, amplitude, (3, 7)) / k[:, None]
    base = np.sin(np.pi * tau[:, None] * k[None]) @ coef  # [T, 7]
    return base * np.sin(np.pi * tau)[:, None] ** 2


def _check(q: np.ndarray, phantom: Phantom | None, indentation: float, rate_hz: float) -> str | None:
    """Why a trajectory is unacceptable, or None."""
    lim = load_panda().limits
    if np.any(q < lim.lower + JOINT_MARGIN - 1e-9) or np.any(q > lim.upper - JOINT_MARGIN + 1e-9):
        return "joint limits"
    if np.any(np.abs(np.diff(q, axis=0)) * rate_hz > VELOCITY_FRACTION * lim.velocity):
        return "joint velocity"
    if phantom is None:
        return None
    p, _ = forward_kinematics(q)
    surf = surface_height(phantom, p[:, 0], p[:, 1])
    # indentation is along the (tilted) normal: its vertical depth is indentation / n_z
    n_z = patch_normal(phantom, p[:, 0], p[:, 1])[:, 2]
    if np.any(p[:, 2] < surf - indentation / n_z - 1.5e-3):
        return "contact point below the surface"
    hand, _ = forward_kinematics(q, "panda_hand")
    if np.any(hand[:, 2] < surface_height(phantom, hand[:, 0], hand[:, 1]) + HAND_CLEARANCE):
        return "hand too close to the surface"
    for link in ("panda_link4", "panda_link5", "panda_link6", "panda_link7"):  # every link clear of the scene
        lp, _ = forward_kinematics(q[:: max(1, len(q) // 24)], link)
        if np.any(lp[:, 2] < surface_height(phantom, lp[:, 0], lp[:, 1]) + LINK_CLEARANCE):
            return f"{link} too close to the surface"
    return None


def _slow_down(q: np.ndarray, rate: float) -> tuple[np.ndarray, float]:
    """Lower the recording rate (stretch time) until no joint exceeds 90 % of the allowed speed."""
    frac = float(np.max(np.abs(np.diff(q, axis=0)) * rate / load_panda().limits.velocity))
    if frac > 0.9 * VELOCITY_FRACTION:
        rate *= 0.9 * VELOCITY_FRACTION / frac
    return np.arange(len(q)) / rate, rate


def _arc_param(points: np.ndarray, knots: np.ndarray | None = None) -> np.ndarray:
    """Spline parameter of the knots in [0, 1]: Cartesian path length plus 0.08 m per radian of
    the largest joint step, so the timing slows down where the joints move much."""
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if knots is not None:
        step = step + 0.08 * np.max(np.abs(np.diff(knots, axis=0)), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    return s / s[-1]


def _cone_axis(rng: np.random.Generator, n: np.ndarray, max_deg: float, sd_deg: float) -> tuple[np.ndarray, float]:
    """``n`` tilted by a random angle (|N(0, sd)|, at most ``max_deg``) towards a random side."""
    ang = float(min(abs(rng.normal(0.0, np.radians(sd_deg))), np.radians(max_deg)))
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    phi = rng.uniform(0, 2 * np.pi)
    out = np.cos(ang) * n + np.sin(ang) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    return out / np.linalg.norm(out), float(np.degrees(ang))


def _robot_side(target: np.ndarray) -> np.ndarray:
    """Unit (3,) horizontal direction from ``target`` towards the robot's base."""
    b = -np.asarray(target[:2], float)
    return np.array([*(b / max(np.linalg.norm(b), 1e-9)), 0.0])


def _elbow_drift(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A seed offset (7,) along the arm's self-motion (joints 3, 5, 7): the elbow and wrist a
    teacher happens to hold; the IK keeps the task and lands near the shifted seed."""
    d = np.zeros(7)
    d[[2, 4, 6]] = rng.normal(0.0, [0.03, 0.03, 0.05]) * scale
    return d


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
    side = _robot_side(target)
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
        f_up, tilt = _cone_axis(rng, n, 4.0, 1.5)  # the finger's direction (pointing out of the skin)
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
        axes = np.array([_slerp_axis(axis_home, -f_up, float(min(1.0, 1.6 * ui))) for ui in u[:, 0]]
                        + [-f_up] * len(line))
        drift = _elbow_drift(rng)
        try:
            # seeded at the scene's nominal reach posture (plus the teacher's drift): the arm's
            # self-motion stays where the teacher holds it instead of where damped least squares
            # from HOME happens to leave it (the wrist is near-redundant there, joints 5 and 7)
            q_nom = reach_end_posture(phantom, landmark)
            q_pre = inverse_kinematics(pre, axis=-f_up, q0=q_nom + drift, margin=JOINT_MARGIN,
                                       rest_gain=REST_GAIN, max_iter=600)
            seeds = HOME + np.minimum(1.0, _arc_param(bez)[1:, None] * 1.0) * (q_pre - HOME)
            knots = np.array([inverse_kinematics(p, axis=ax, q0=sd, margin=JOINT_MARGIN)
                              for p, ax, sd in zip(bez[1:-1], axes[1:len(bez) - 1], seeds[:-1])])
            knots = np.concatenate([knots, _solve_knots(pts[len(bez) - 1:], axes[len(bez) - 1:], q_pre)])
        except IKError as exc:
            reason = f"IK: {exc}"
            continue
        if np.max(np.abs(np.diff(np.concatenate([HOME[None], knots]), axis=0))) > 0.5:
            reason = "IK branch jump"
            continue
        knots = np.concatenate([HOME[None], knots])
        arc = _arc_param(pts, knots)
        s, time, rate, pause = _timing(rng, n_range, pause_at=float(arc[len(bez)]), p_pause=0.5)
        q = _natural_spline(arc, knots, s)
        tau = np.linspace(0.0, 1.0, len(s))
        q = q + _joint_noise(rng, tau, 1e-3)
        q[0], q[-1] = HOME, knots[-1]
        time, rate = _slow_down(q, rate)
        reason = _check(q, phantom, indent, rate)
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
        drift = _elbow_drift(rng, 0.5)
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
        arc = _arc_param(pts, knots)
        s, time, rate, pause = _timing(rng, n_range, pause_at=float(rng.uniform(0.3, 0.7)), p_pause=0.3)
        q = _natural_spline(arc, knots, s)
        tau = np.linspace(0.0, 1.0, len(s))
        q = q + _joint_noise(rng, tau, 3e-4)
        q[0], q[-1] = knots[0], knots[-1]
        time, rate = _slow_down(q, rate)
        reason = _check(q, phantom, float(max(d0, d1)) + 0.5e-3, rate)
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
