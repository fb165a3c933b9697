"""``make_safe``: the six stages between a model output and a plan the Panda may execute.

1. start state   condition the ProMP on q(0) = the robot's state        (safety.start)
2. joint limits  QP projection of the weights inside the limits          (safety.projection)
3. collision     table, phantom, self-collision, contact rules, fcl      (safety.collision)
4. retiming      TOPP-RA within scaled velocity/acceleration + speed caps (safety.retime)
5. jerk / ends   jerk-limited 1 kHz time law, zero velocity/acceleration  (safety.retime)
6. verification  independent re-check with pinocchio + coal              (safety.verify)

Any stage may refuse with a :class:`~deepmp_edge.safety.report.PlanRefused` subclass carrying the report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.joints import N_JOINTS
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import load_panda
from deepmp_edge.core.validate import as_array

from deepmp_edge.safety.collision import check_collisions
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.projection import QPError, project_weights
from deepmp_edge.safety.report import JointLimitRefusal, PlanRefused, SafetyReport, StartStateRefusal
from deepmp_edge.safety.retime import retime
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.start import check_start_state, condition_on_start
from deepmp_edge.safety.verify import TASKS, verify_plan

__all__ = ["SafePlan", "make_safe"]


@dataclass(frozen=True)
class SafePlan:
    """A verified 1 kHz plan.

    Attributes
    ----------
    t : array, shape (K,), seconds from 0, step 1 ms
    q, qd, qdd : arrays, shape (K, 7)
    s : array, shape (K,), ProMP phase of each sample
    weights : array, shape (7 * N,), the corrected ProMP weights the plan follows
    report : SafetyReport (passed)
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    s: np.ndarray
    weights: np.ndarray
    report: SafetyReport

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def _weights_of(x: object, cfg: ProMPConfig) -> tuple[np.ndarray, str]:
    a = as_array("weights_or_trajectory", x, ndim=(1, 2))
    if a.ndim == 1:
        if a.shape[0] != cfg.n_weights:
            raise ValueError(f"weights_or_trajectory: expected {cfg.n_weights} weights, got {a.shape[0]}")
        return a, "weights"
    if a.shape[1] != N_JOINTS or a.shape[0] < 2:
        raise ValueError(f"weights_or_trajectory: expected a (T, {N_JOINTS}) trajectory, got {a.shape}")
    return promp.trajectory_to_weights(a, cfg), f"trajectory ({a.shape[0]} samples, ridge fit)"


def make_safe(
    weights_or_trajectory: np.ndarray,
    start_state: np.ndarray,
    scene: Scene,
    task: str,
    config: SafetyConfig,
    promp_config: ProMPConfig,
    weight_cov: np.ndarray | None = None,
) -> SafePlan:
    """Turn a model output into a verified 1 kHz plan, or refuse.

    Parameters
    ----------
    weights_or_trajectory : array, shape (7 * N,) ProMP weights in ``promp_config``, or (T, 7)
        a joint trajectory (e.g. a d-DMP rollout), ridge-fitted to weights first.
    start_state : array, shape (7,)
        The robot's current joint state (HOME for RTP, the nipple contact pose for WPP).
    scene : Scene
    task : 'rtp', 'wpp' or 'transfer' (contact rules: see :data:`deepmp_edge.safety.verify.TASKS`)
    config : SafetyConfig
    promp_config : ProMPConfig
    weight_cov : array, shape (7 * N, 7 * N), optional
        Prior covariance for conditioning (the model card's test residuals); isotropic if None.

    Returns
    -------
    SafePlan

    Raises
    ------
    PlanRefused
        (a subclass naming the stage) with ``.report``.
    ValueError
        Malformed inputs (shapes, NaN, unknown task).
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    cfg = promp_config
    w_in, kind = _weights_of(weights_or_trajectory, cfg)
    start = as_array("start_state", start_state, shape=(N_JOINTS,))
    if weight_cov is not None:
        weight_cov = as_array("weight_cov", weight_cov, shape=(cfg.n_weights, cfg.n_weights))
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a safety.Scene, got {type(scene).__name__}")
    lim = load_panda().limits
    report = SafetyReport(task=task, config=config.to_dict(), start_state=start.tolist())
    report.corrections["input"] = kind
    report.corrections["scene"] = scene.to_dict()
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        report.durations[stage] = (now - clock) * 1e3
        clock = now

    # 1. start state
    why = check_start_state(start, lim.lower, lim.upper, config.position_margin)
    if why is not None:
        report.add("start.within_limits", 0.0, 1.0, False, why)
        raise StartStateRefusal(why, report)
    cond = condition_on_start(w_in, start, cfg, weight_cov, config.prior_std)
    dev = float(np.max(np.abs(cond.deviation)))
    report.corrections["start_deviation"] = cond.deviation.tolist()
    report.corrections["start_max_change"] = cond.max_change
    report.corrections["start_prior"] = cond.prior
    ok = dev <= config.max_start_deviation
    report.add("start.deviation", dev, config.max_start_deviation, ok,
               f"max |q_pred(0) - start| before conditioning, rad ({cond.prior} prior)")
    lap("start")
    if not ok:
        raise StartStateRefusal(
            f"predicted trajectory starts {dev:.3f} rad from the robot's state (bound "
            f"{config.max_start_deviation} rad)", report)

    # 2. joint limits
    q_c = promp.weights_to_trajectory(cond.weights, cfg)
    worst = float(np.max(np.maximum(lim.lower + config.position_margin - q_c, q_c - lim.upper + config.position_margin)))
    if worst > config.max_projection_correction:
        report.add("limits.correction", worst, config.max_projection_correction, False,
                   "rad; lower bound: the trajectory leaves the margin band by this much")
        raise JointLimitRefusal(
            f"trajectory leaves the joint limits by {worst:.3f} rad, more than the "
            f"{config.max_projection_correction} rad a projection may correct", report)
    try:
        proj = project_weights(cond.weights, start, cfg, lim.lower, lim.upper, config.position_margin,
                               config.projection_grid)
    except QPError as exc:
        report.add("limits.qp", 0.0, 1.0, False, str(exc))
        raise JointLimitRefusal(f"joint-limit projection failed: {exc}", report) from None
    report.corrections["projection_joints"] = [j + 1 for j in proj.projected_joints]
    report.corrections["projection_max_change"] = proj.max_correction
    report.corrections["projection_grid"] = proj.grid
    ok = proj.max_correction <= config.max_projection_correction
    report.add("limits.correction", proj.max_correction, config.max_projection_correction, ok,
               f"max joint change by the QP over the trajectory, rad (joints {report.corrections['projection_joints']})")
    report.add("limits.min_distance", float(proj.min_distance.min()), 0.5 * config.position_margin,
               bool(proj.min_distance.min() >= 0.5 * config.position_margin - 1e-9),
               f"certified distance to a position limit at every instant (grid {proj.grid}, "
               f"excursion bound {proj.excursion_bound.max():.2e} rad), rad")
    lap("projection")
    if not ok:
        raise JointLimitRefusal(
            f"joint-limit correction {proj.max_correction:.3f} rad exceeds the "
            f"{config.max_projection_correction} rad bound", report)
    if proj.min_distance.min() < 0.5 * config.position_margin - 1e-9:
        raise JointLimitRefusal("projected trajectory is not certified inside the position limits", report)
    w = proj.weights

    # 3. collision and contact
    col = check_collisions(w, cfg, scene, task, config, report)
    lap("collision")

    # 4 + 5. retiming, jerk and end conditions
    timed = retime(w, cfg, col.phases, col.contact_gap, config, report, lim, check_poses=col.poses)
    lap("retime")

    # 6. independent verification
    verify_plan((timed.t, timed.q), scene, task, config, start, report)
    lap("verify")
    report.passed = True
    report.reason = None
    return SafePlan(t=timed.t, q=timed.q, qd=timed.qd, qdd=timed.qdd, s=timed.s, weights=w, report=report)
