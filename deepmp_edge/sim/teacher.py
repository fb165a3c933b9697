"""How the simulated teacher moves, shared by every demonstration (:mod:`deepmp_edge.sim.demonstrations`).

A guide path's knots are solved by IK warm-started from the previous knot (:func:`solve_knots`),
joined by a natural cubic spline in path length (:func:`natural_spline`, :func:`arc_param`) and
timed by a warped minimum-jerk profile with an optional dwell (:func:`timing`); smooth joint
noise (:func:`joint_noise`) adds human variability, the finger's tilt and the elbow the teacher
holds are drawn by :func:`cone_axis` and :func:`elbow_drift`. :func:`slow_down` lowers the
recording rate where a joint would move too fast and :func:`check_demo` says why a draw is
unacceptable (then the caller redraws).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core.geometry import min_jerk
from deepmp_edge.core.robot import forward_kinematics, inverse_kinematics, load_panda
from deepmp_edge.sim.phantom import Phantom, patch_normal, surface_height

__all__ = ["JOINT_MARGIN", "HAND_CLEARANCE", "LINK_CLEARANCE", "TIME_WARP", "VELOCITY_FRACTION", "Demo", "DemoError",
           "arc_param", "check_demo", "cone_axis", "elbow_drift", "joint_noise", "natural_spline", "robot_side",
           "slerp_axis", "slow_down", "solve_knots", "timing"]

#: Every demonstration stays this far (rad) inside the position limits.
JOINT_MARGIN = 0.05
#: Hand origin (``panda_hand``) clearance above the scene's surface, metres.
HAND_CLEARANCE = 0.03
#: Link origins (``panda_link4`` .. ``panda_link7``) clearance above the scene's surface, metres.
LINK_CLEARANCE = 0.05
#: Amplitude of the demonstrations' monotone time warp (speed profile; 0.25 in generator 1.x).
TIME_WARP = 0.12
#: Demonstrations move no joint faster than this fraction of its velocity limit.
VELOCITY_FRACTION = 0.5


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


def natural_spline(x: np.ndarray, y: np.ndarray, xe: np.ndarray) -> np.ndarray:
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


def slerp_axis(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    ang = np.arccos(np.clip(a @ b, -1.0, 1.0))
    if ang < 1e-9:
        return a
    return (np.sin((1 - u) * ang) * a + np.sin(u * ang) * b) / np.sin(ang)


def solve_knots(points: np.ndarray, axes: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """IK at every knot, each warm-started from the previous solution: (K, 3), (K, 3) -> (K, 7)."""
    out = np.empty((len(points), 7))
    q = q_seed
    for i, (p, ax) in enumerate(zip(points, axes)):
        q = inverse_kinematics(p, axis=ax, q0=q, margin=JOINT_MARGIN)
        out[i] = q
    return out


def timing(rng: np.random.Generator, n_range: tuple[int, int], pause_at: float | None = None,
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


def joint_noise(rng: np.random.Generator, tau: np.ndarray, amplitude: float) -> np.ndarray:
    """Smooth joint perturbation (T, 7), zero in value and slope at both ends."""
    k = np.arange(1, 4)
    coef = rng.normal(0.0, amplitude, (3, 7)) / k[:, None]
    base = np.sin(np.pi * tau[:, None] * k[None]) @ coef  # [T, 7]
    return base * np.sin(np.pi * tau)[:, None] ** 2


def check_demo(q: np.ndarray, phantom: Phantom | None, indentation: float, rate_hz: float) -> str | None:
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


def slow_down(q: np.ndarray, rate: float) -> tuple[np.ndarray, float]:
    """Lower the recording rate (stretch time) until no joint exceeds 90 % of the allowed speed."""
    frac = float(np.max(np.abs(np.diff(q, axis=0)) * rate / load_panda().limits.velocity))
    if frac > 0.9 * VELOCITY_FRACTION:
        rate *= 0.9 * VELOCITY_FRACTION / frac
    return np.arange(len(q)) / rate, rate


def arc_param(points: np.ndarray, knots: np.ndarray | None = None) -> np.ndarray:
    """Spline parameter of the knots in [0, 1]: Cartesian path length plus 0.08 m per radian of
    the largest joint step, so the timing slows down where the joints move much."""
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if knots is not None:
        step = step + 0.08 * np.max(np.abs(np.diff(knots, axis=0)), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    return s / s[-1]


def cone_axis(rng: np.random.Generator, n: np.ndarray, max_deg: float, sd_deg: float) -> tuple[np.ndarray, float]:
    """``n`` tilted by a random angle (|N(0, sd)|, at most ``max_deg``) towards a random side."""
    ang = float(min(abs(rng.normal(0.0, np.radians(sd_deg))), np.radians(max_deg)))
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    phi = rng.uniform(0, 2 * np.pi)
    out = np.cos(ang) * n + np.sin(ang) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    return out / np.linalg.norm(out), float(np.degrees(ang))


def robot_side(target: np.ndarray) -> np.ndarray:
    """Unit (3,) horizontal direction from ``target`` towards the robot's base."""
    b = -np.asarray(target[:2], float)
    return np.array([*(b / max(np.linalg.norm(b), 1e-9)), 0.0])


def elbow_drift(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A seed offset (7,) along the arm's self-motion (joints 3, 5, 7): the elbow and wrist a
    teacher happens to hold; the IK keeps the task and lands near the shifted seed."""
    d = np.zeros(7)
    d[[2, 4, 6]] = rng.normal(0.0, [0.03, 0.03, 0.05]) * scale
    return d
