"""Stages 4 and 5: time-optimal retiming with TOPP-RA, then a jerk-limited 1 kHz time law.

Stage 4 (TOPP-RA)
    The path is the ProMP curve itself, q(s) = Psi(s) w with exact derivatives from
    :func:`deepmp_edge.core.promp.basis` (never noisy samples). TOPP-RA is our numpy
    implementation, :func:`deepmp_edge.safety.topp.parameterize` (toppra's algorithm and
    discretisation, each stage's LP in closed form); toppra itself is kept as the reference
    (``_run_toppra``: the benchmark and ``tests/safety/test_topp.py`` compare the two) and is
    never imported by the runtime. Constraints on ``retime_grid`` points:
    joint velocity and acceleration limits times ``velocity_scale`` / ``acceleration_scale``,
    and a speed cap on the contact point, ``free_speed`` in free motion and ``approach_speed``
    where the tactile finger is within ``approach_distance`` of the phantom or in contact (both
    times ``speed_cap_factor``). The cap enters TOPP-RA as a path-varying joint velocity limit
    |q_j'(s)| sdot <= |q_j'(s)| v_cap / |p'(s)|, which bounds sdot by v_cap / |p'(s)| exactly.
    Where a 1 kHz sample breaks the cap inside a grid step where the cap drops, the next attempt
    holds the step's lower cap at both its ends (:func:`_lowered_at_steps`).
    A path TOPP-RA cannot traverse (:class:`~deepmp_edge.safety.topp.PathNotTraversable`) is
    retried with halved scales, then refused.

    Why ``retime_grid`` points (150, the ProMP's own sample grid): TOPP-RA holds its constraints
    at the gridpoints only, and stage 5 re-measures every 1 kHz sample against the full limits
    anyway, so the grid needs only to be fine enough that the first attempt passes within the
    slack of ``velocity_scale`` / ``acceleration_scale`` (0.5): with N <= 10 basis functions of
    width 0.5 / (N - 1)^2 the path's derivatives change little between 150 points. It is also a
    grid stage 3 always checks, so its forward kinematics are reused (``check_poses``), and the
    path and its derivatives are evaluated on it once for all attempts.

Stage 5 (jerk and end conditions)
    TOPP-RA's time law s0(t) (piecewise-constant sddot, sdot = 0 at both ends) is sampled at
    1 kHz, padded with s = 0 before and s = 1 after, and filtered twice with a moving average of
    ``filter_window`` seconds. Each pass adds one order of smoothness: sddot becomes continuous
    and sdddot bounded (|sdddot| <= 2 max|sddot| / window), velocity and acceleration are zero
    at both ends, s runs exactly from 0 to 1 and stays monotone (positive kernel), so the robot
    follows the very curve stage 3 checked. The motion lasts two windows longer. The 1 kHz
    result is then measured against the full Franka limits and the stated speed caps; on a
    violation the exceeded limit's own scale is lowered by 0.95 / ratio, at most halved (jerk:
    the filter window doubled), and TOPP-RA runs again (``retime_attempts`` times in all).

:class:`RetimeStage` is stages 4 and 5 behind the stages' interface (:mod:`deepmp_edge.safety.findings`).
"""

from __future__ import annotations

from dataclasses import dataclass
import types
from typing import ClassVar

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.joints import CONTROL_RATE_HZ
from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import JointLimits, load_panda

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.findings import Draft, Findings, StageOutcome, record
from deepmp_edge.safety.report import RetimingRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.topp import PathNotTraversable, parameterize

__all__ = ["RetimeStage", "TimedTrajectory", "retime", "contact_speed_profile", "speed_caps"]


@dataclass(frozen=True)
class TimedTrajectory:
    """A 1 kHz trajectory along the ProMP curve.

    Attributes
    ----------
    t : array, shape (K,), seconds from 0
    s : array, shape (K,), phase, 0 to 1
    q, qd, qdd : arrays, shape (K, 7)
    topp_duration : float
        Duration of TOPP-RA's time law before filtering, s.
    attempts : int
    """

    t: np.ndarray
    s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    topp_duration: float
    attempts: int


def contact_speed_profile(weights: np.ndarray, cfg: ProMPConfig, s: np.ndarray, poses: np.ndarray | None = None,
                          derivatives: tuple | None = None) -> np.ndarray:
    """|dp/ds| of the contact point along the curve, shape (S,).

    dp/ds = sum_j z_j x (p - o_j) dq_j/ds with z_j, o_j joint j's axis and origin: the linear
    part of the contact frame's Jacobian, for all S phases in one batched pass. ``poses``
    (S, 8, 4, 4), the joint placements at ``s``, are reused when given (stage 3's FK pass), as
    are ``derivatives`` (q, dq/ds), each (S, 7), the curve at ``s``.
    """
    q, dq = derivatives[:2] if derivatives is not None else promp.trajectory_derivatives(weights, cfg, s, 1)
    if poses is None:
        poses = joint_poses(q)
    p = poses[:, 7, :3, :3] @ robot_geometry().contact_point + poses[:, 7, :3, 3]  # [S, 3]
    axes, origins = poses[:, 1:, :3, 2], poses[:, 1:, :3, 3]  # [S, 7, 3]
    dp = np.einsum("sjc,sj->sc", np.cross(axes, p[:, None] - origins), dq)
    return np.linalg.norm(dp, axis=1)


def speed_caps(s: np.ndarray, gap_phases: np.ndarray, gap: np.ndarray, config: SafetyConfig) -> np.ndarray:
    """Contact-point speed cap at phases ``s`` (S,): slow where any check pose within half a grid
    step is closer than ``approach_distance`` to the phantom (or in contact)."""
    half = 0.5 / max(len(s) - 1, 1)
    near_pts = gap_phases[gap < config.approach_distance]
    caps = np.full(len(s), config.free_speed)
    if len(near_pts):
        idx = np.searchsorted(near_pts, s - half)
        hit = (idx < len(near_pts)) & (near_pts[np.minimum(idx, len(near_pts) - 1)] <= s + half)
        caps[hit] = config.approach_speed
    return caps


def _time_law(ss: np.ndarray, sd: np.ndarray, rate: float) -> tuple[np.ndarray, float]:
    """s0 sampled at ``rate`` from gridpoints ss (S,) and sdot (S,), constant sddot per segment."""
    ds = np.diff(ss)
    vsum = sd[:-1] + sd[1:]
    if np.any(vsum <= 0):
        raise ValueError("TOPP-RA profile stops inside the path")
    dt = 2.0 * ds / vsum
    tg = np.concatenate([[0.0], np.cumsum(dt)])
    acc = (sd[1:] ** 2 - sd[:-1] ** 2) / (2.0 * ds)
    n = int(np.ceil(tg[-1] * rate)) + 1
    t = np.minimum(np.arange(n) / rate, tg[-1])
    i = np.clip(np.searchsorted(tg, t, side="right") - 1, 0, len(ds) - 1)
    tau = t - tg[i]
    s0 = np.minimum(ss[i] + sd[i] * tau + 0.5 * acc[i] * tau**2, 1.0)
    s0[-1] = 1.0
    return np.maximum.accumulate(s0), float(tg[-1])


def _smooth(s0: np.ndarray, window: int) -> np.ndarray:
    """Two moving averages of ``window`` samples over s0 padded with 0 before and 1 after."""
    box = np.full(window, 1.0 / window)
    x = np.concatenate([np.zeros(2 * window), s0, np.ones(2 * window)])
    y = np.convolve(np.convolve(x, box, mode="valid"), box, mode="valid")
    first = int(np.flatnonzero(y > 0)[0]) - 1
    last = int(np.flatnonzero(y < 1)[-1]) + 1
    y = y[max(first, 0) : last + 1].copy()
    y[0], y[-1] = 0.0, 1.0
    return y


class _NoPlotting(types.ModuleType):
    """Stands in for ``matplotlib.pyplot`` while toppra is imported (module docstring of :func:`_toppra`)."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        raise RuntimeError(f"matplotlib.pyplot.{name}: toppra's plotting is not available in deepmp-edge")


def _toppra():
    """``(toppra.algorithm, toppra.constraint, AbstractGeometricPath)``, imported without matplotlib.

    ``toppra.algorithm`` imports ``matplotlib.pyplot`` at its top for its plotting helpers, which
    the safety stage never calls; that import was 0.75 s of CPU and 28 MB of a cold
    ``deepmp-edge plan`` (3.40 -> 2.65 s, 294 -> 266 MB peak RSS). While toppra is first imported a
    placeholder module (every attribute raises) stands in for ``matplotlib`` and
    ``matplotlib.pyplot``; it is removed again straight after, so a later real import of
    matplotlib (the rehearsal's plots) is untouched. When matplotlib (or any part of it) is
    already loaded, nothing is replaced.
    """
    import sys

    stubs = [] if "matplotlib" in sys.modules else ["matplotlib", "matplotlib.pyplot"]
    for m in stubs:
        sys.modules[m] = _NoPlotting(m)
    if stubs:
        sys.modules["matplotlib"].pyplot = sys.modules["matplotlib.pyplot"]
    try:
        import toppra.algorithm as algo
        import toppra.constraint as constraint
        from toppra.interpolator import AbstractGeometricPath
    finally:
        for m in stubs:
            if isinstance(sys.modules.get(m), _NoPlotting):
                del sys.modules[m]
    return algo, constraint, AbstractGeometricPath


def _velocity_bounds(limits, caps_scaled, dp_ds, dq, vscale) -> np.ndarray:
    """Joint velocity bound per gridpoint (S, 7): the scaled limit, and the contact-speed cap as
    |q_j'(s)| v_cap / |p'(s)| (so that sdot <= v_cap / |p'(s)| exactly), plus 1e-9 rad/s."""
    vmax = limits.velocity * vscale
    with np.errstate(divide="ignore", invalid="ignore"):
        sd_cart = np.where(dp_ds > 1e-9, caps_scaled / dp_ds, np.inf)  # [S]
    return np.minimum(vmax[None], np.abs(dq) * sd_cart[:, None]) + 1e-9  # [S, 7]


def _run_topp(limits, caps_scaled, dp_ds, grid, vscale, ascale, on_grid) -> np.ndarray:
    """sdot at the gridpoints from :func:`deepmp_edge.safety.topp.parameterize` (raises
    :class:`~deepmp_edge.safety.topp.PathNotTraversable`)."""
    vgrid = _velocity_bounds(limits, caps_scaled, dp_ds, on_grid[1], vscale)
    return parameterize(grid, on_grid[1], on_grid[2], vgrid, limits.acceleration * ascale).sd


def _run_toppra(weights, cfg, limits, caps_scaled, dp_ds, grid, vscale, ascale, on_grid=None):
    """The reference: toppra itself on the same path, grid and constraints (sdot at the
    gridpoints, or None). Not used by the stage; the benchmark and tests/safety/test_topp.py
    compare :func:`_run_topp` with it."""
    algo, constraint, AbstractGeometricPath = _toppra()

    on_grid = on_grid if on_grid is not None else promp.trajectory_derivatives(weights, cfg, grid, 2)

    class ProMPPath(AbstractGeometricPath):
        """q(s) = Psi(s) w with exact phase derivatives (evaluated once on the grid TOPP-RA asks for)."""

        def __call__(self, path_positions, order=0):
            s = np.atleast_1d(np.asarray(path_positions, dtype=float))
            if order <= 2 and s.shape == grid.shape and np.array_equal(s, grid):
                out = on_grid[order]
            else:
                out = promp.weights_to_trajectory(weights, cfg, z=s, order=order)
            return out[0] if np.ndim(path_positions) == 0 else out

        @property
        def dof(self):
            return cfg.n_joints

        @property
        def path_interval(self):
            return np.array([0.0, 1.0])

    path = ProMPPath()
    vgrid = _velocity_bounds(limits, caps_scaled, dp_ds, path(grid, 1), vscale)
    bounds = np.stack([-vgrid, vgrid], axis=2)  # [S, 7, 2]: what vlim returns, built once
    lookup = {float(s): b for s, b in zip(grid, bounds)}

    def vlim(s: float) -> np.ndarray:
        b = lookup.get(float(s))
        if b is None:
            b = bounds[int(np.argmin(np.abs(grid - s)))]
        return b.copy()

    cons = [
        constraint.JointVelocityConstraintVarying(vlim),
        constraint.JointAccelerationConstraint(limits.acceleration * ascale),
    ]
    inst = algo.TOPPRA(cons, path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    _, sd, _ = inst.compute_parameterization(0.0, 0.0)  # sd: sdot at the gridpoints, or None
    return sd


def _on_grid(weights: np.ndarray, cfg: ProMPConfig, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, q', q'') on the uniform grid of ``n`` phases, each (n, 7), from the cached grid basis
    (:func:`deepmp_edge.core.promp.basis_on_grid`: the values of ``trajectory_derivatives``)."""
    w = np.asarray(weights, dtype=float).reshape(cfg.n_joints, cfg.n_basis)
    return tuple(promp.basis_on_grid(cfg, n, k) @ w.T for k in range(3))


def _lowered_at_steps(topp_caps: np.ndarray, caps: np.ndarray, grid: np.ndarray, over: np.ndarray) -> np.ndarray:
    """TOPP-RA's gridpoint caps (S,) lowered at both ends of every grid step where the cap
    changes and a 1 kHz sample broke it (phases ``over``): each to the lowest cap of itself and
    its neighbours.

    TOPP-RA holds the caps at the gridpoints only, and the 1 kHz samples are measured against
    them linearly interpolated: where the cap steps down (free -> approach speed) the time law
    (sdot^2 linear in s between gridpoints) bulges above the interpolated cap inside that step,
    by up to ~15 %, and scaling every cap (:func:`_rescaled`, which still follows: the jerk
    filter's spread of speed is the other cause) leaves a violation of that shape (1.145 ->
    1.113 -> 1.095 over three attempts on one transfer, then refused). With the step's lower cap
    at both its ends the bulge stays under it. A plan that held on its first attempt is retimed
    exactly as before.

    On 300 synthetic joint lines (100 each with one cap step, one slow window, caps alternating
    at random) scaling alone refused 22 that this holds, this refuses 10 that scaling alone held
    (all with caps alternating at random, over max_duration), and with one step or one window it
    refuses none that scaling alone held.
    """
    seg = np.clip(np.searchsorted(grid, over, side="right") - 1, 0, len(grid) - 2)
    seg = seg[caps[seg] != caps[seg + 1]]
    at = unique_sorted(np.concatenate([seg, seg + 1]))
    out = topp_caps.copy()
    if len(at):
        low = np.minimum(caps[np.maximum(at - 1, 0)], caps[np.minimum(at + 1, len(caps) - 1)])
        out[at] = np.minimum(out[at], np.minimum(caps[at], low))
    return out


def _rescaled(ratios: dict, vscale: float, ascale: float, fscale: float, window: float) -> tuple:
    """The next attempt's scales after a 1 kHz violation: each exceeded ratio r lowers only its
    own remedy, by 0.95 / r (at most halving it): the velocity and acceleration scales for a
    joint limit, the contact-speed factor for a cap, a doubled filter window (jerk ~ 1 / window)
    for jerk. Halving everything on any violation (the first design) doubled a plan's
    duration for a 30 % overshoot of one cap (a 18 s transfer became 36 s, past max_duration)."""
    f = {k: max(0.5, 0.95 / r) for k, r in ratios.items() if r > 1.0}
    if "velocity" in f or "acceleration" in f:
        g = min(f.get("velocity", 1.0), f.get("acceleration", 1.0))
        vscale, ascale = g * vscale, g * ascale
    if "contact_speed" in f:
        fscale *= f["contact_speed"]
    if "jerk" in f:
        window *= 2.0
    return vscale, ascale, fscale, window


def retime(
    weights: np.ndarray,
    cfg: ProMPConfig,
    gap_phases: np.ndarray,
    gap: np.ndarray,
    config: SafetyConfig,
    report: SafetyReport,
    limits: JointLimits | None = None,
    check_poses: np.ndarray | None = None,
) -> TimedTrajectory:
    """Stages 4 and 5 on the ProMP curve of ``weights``.

    Parameters
    ----------
    weights : array, shape (7 * N,)
    gap_phases, gap : arrays, shape (C,)
        Stage 3's check phases and the tactile finger's vertical gap to the phantom there.
    check_poses : array, shape (C, 8, 4, 4), optional
        Stage 3's joint placements at ``gap_phases``: reused where the retiming grid is among
        them (the default grid is the ProMP's own sample grid, which stage 3 always checks).
    report : SafetyReport
        The checks of stages 4 and 5 are added to it.

    Raises
    ------
    RetimingRefusal
        TOPP-RA finds no parameterisation, or the 1 kHz result breaks a limit after every
        attempt, or the plan is longer than ``max_duration``.
    """
    outcome = _run_retime(weights, cfg, gap_phases, gap, config, limits or load_panda().limits, check_poses)
    return record(outcome, report)


@dataclass(frozen=True)
class RetimeStage:
    """Stages 4 and 5 on the projected weights' curve, slowed where stage 3 found the finger near
    the phantom; returns a :class:`TimedTrajectory`."""

    name: ClassVar[str] = "retime"

    def run(self, draft: Draft) -> StageOutcome:
        col = draft.collision
        return _run_retime(draft.projection.weights, draft.promp_config, col.phases, col.contact_gap, draft.config,
                           draft.limits, col.poses)


def _run_retime(weights, cfg, gap_phases, gap, config, limits, check_poses, reference: bool = False) -> StageOutcome:
    """Stages 4 and 5; ``reference``: toppra itself instead of :mod:`deepmp_edge.safety.topp`
    (the benchmark's and the reference test's comparison; the runtime never imports toppra)."""
    found = Findings()
    rate = CONTROL_RATE_HZ
    dt = 1.0 / rate
    grid = np.linspace(0.0, 1.0, config.retime_grid)
    grid_poses = None
    if check_poses is not None and len(check_poses) == len(gap_phases):
        idx = np.clip(np.searchsorted(gap_phases, grid - 1e-12), 0, len(gap_phases) - 1)
        if np.all(np.abs(gap_phases[idx] - grid) <= 1e-12):
            grid_poses = check_poses[idx]
    on_grid = _on_grid(weights, cfg, len(grid))
    dp_ds = contact_speed_profile(weights, cfg, grid, grid_poses, on_grid)
    caps = speed_caps(grid, gap_phases, gap, config)
    topp_caps = caps.copy()  # what TOPP-RA holds at the gridpoints (lowered where a step broke the cap)
    vscale, ascale, fscale, window = (config.velocity_scale, config.acceleration_scale,
                                      config.speed_cap_factor, config.filter_window)
    reason = "not attempted"
    for attempt in range(1, config.retime_attempts + 1):
        if reference:
            sd = _run_toppra(weights, cfg, limits, topp_caps * fscale, dp_ds, grid, vscale, ascale, on_grid)
        else:
            try:
                sd = _run_topp(limits, topp_caps * fscale, dp_ds, grid, vscale, ascale, on_grid)
            except PathNotTraversable as exc:
                sd, reason = None, f"TOPP-RA found no feasible parameterisation ({exc.reason})"
        if sd is None or not np.all(np.isfinite(sd)):
            if reference:
                reason = "TOPP-RA found no feasible parameterisation (returned None)"
            vscale, ascale, fscale = 0.5 * vscale, 0.5 * ascale, 0.5 * fscale
            continue
        sd = np.clip(sd, 0.0, None)
        sd[0] = sd[-1] = 0.0
        s0, topp_t = _time_law(grid, sd, rate)
        s = _smooth(s0, max(2, int(round(window * rate))))
        sdot = np.gradient(s, dt)
        sddot = np.gradient(sdot, dt)
        sdot[[0, -1]] = 0.0
        sddot[[0, -1]] = 0.0
        q, d1, d2 = promp.trajectory_derivatives(weights, cfg, s, 2)  # one basis pass at 1 kHz
        qd = d1 * sdot[:, None]
        qdd = d2 * (sdot**2)[:, None] + d1 * sddot[:, None]
        # measure the 1 kHz samples (finite differences of positions) against the full limits
        v = np.diff(q, axis=0) / dt
        a = np.diff(v, axis=0) / dt
        j = np.diff(a, axis=0) / dt
        ratios = {
            "velocity": float(np.max(np.abs(v) / limits.velocity)),
            "acceleration": float(np.max(np.abs(a) / limits.acceleration)),
            "jerk": float(np.max(np.abs(j) / limits.jerk)),
        }
        speed = np.interp(s, grid, dp_ds) * np.abs(sdot)
        cap_t = np.interp(s, grid, caps)
        ratios["contact_speed"] = float(np.max(speed / cap_t))
        duration = (len(s) - 1) * dt
        if all(r <= 1.0 for r in ratios.values()) and duration <= config.max_duration:
            found.add("retime.duration", duration, config.max_duration, True,
                      f"s; TOPP-RA {topp_t:.3f} s + 2 x {window * 1000:.0f} ms filter, attempt {attempt}")
            for name, r in ratios.items():
                found.add(f"retime.{name}_ratio", r, 1.0, True,
                          "max over 1 kHz samples of |value| / limit (contact speed: / stated cap)")
            return found.outcome(TimedTrajectory(
                t=np.arange(len(s)) * dt, s=s, q=q, qd=qd, qdd=qdd, topp_duration=topp_t, attempts=attempt
            ))
        if duration > config.max_duration:
            reason = f"plan lasts {duration:.1f} s, longer than max_duration {config.max_duration:g} s"
            break
        worst = max(ratios, key=ratios.get)
        reason = f"1 kHz trajectory exceeds the {worst} limit by {100 * (ratios[worst] - 1):.1f}% after retiming"
        if ratios["contact_speed"] > 1.0:  # a cap step's shape (its ends lowered) or the filter's spread (below)
            topp_caps = _lowered_at_steps(topp_caps, caps, grid, s[speed > cap_t])
        vscale, ascale, fscale, window = _rescaled(ratios, vscale, ascale, fscale, window)
    found.add("retime.feasible", 0.0, 1.0, False, reason)
    found.refuse(RetimingRefusal, reason)
    return found.outcome(None)
