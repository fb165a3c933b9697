"""``make_safe``: the six stages between a model output and a plan the Panda may execute.

1. start state   condition the ProMP on q(0) = the robot's state        (safety.start)
2. joint limits  QP projection of the weights inside the limits          (safety.projection)
3. collision     table, phantom, self-collision, contact rules, fcl      (safety.collision)
4. retiming      TOPP-RA within scaled velocity/acceleration + speed caps (safety.retime)
5. jerk / ends   jerk-limited 1 kHz time law, zero velocity/acceleration  (safety.retime)
6. verification  independent re-check with pinocchio + coal              (safety.verify)

Each stage is a small object behind one interface (:mod:`deepmp_edge.safety.findings`): it reads
a :class:`~deepmp_edge.safety.findings.Draft` and returns its result, checks, corrections and
refusal, writing nowhere; ``make_safe`` alone assembles the report from them, in stage order, and
raises the first refusal: a :class:`~deepmp_edge.safety.report.PlanRefused` subclass carrying
the report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.joints import N_JOINTS
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import load_panda
from deepmp_edge.core.validate import as_array

from deepmp_edge.safety.collision import CollisionStage
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.findings import Draft, Stage, record
from deepmp_edge.safety.projection import ProjectionStage
from deepmp_edge.safety.report import SafetyReport
from deepmp_edge.safety.retime import RetimeStage
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.start import StartStage
from deepmp_edge.safety.verify import TASKS, VerifyStage

__all__ = ["STAGES", "SafePlan", "make_safe"]

#: The stages in order (stages 4 and 5 are one object): each ``run(draft)`` returns its outcome.
STAGES: tuple[Stage, ...] = (StartStage(), ProjectionStage(), CollisionStage(), RetimeStage(), VerifyStage())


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
    report = SafetyReport(task=task, config=config.to_dict(), start_state=start.tolist())
    report.corrections["input"] = kind
    report.corrections["scene"] = scene.to_dict()
    draft = Draft(w_in, start, scene, task, config, cfg, load_panda().limits, weight_cov)
    for stage in STAGES:
        clock = time.perf_counter()
        outcome = stage.run(draft)
        report.durations[stage.name] = (time.perf_counter() - clock) * 1e3
        result = record(outcome, report)  # raises the stage's refusal
        if result is not None:  # the next stages read it as ``draft.<stage name>``
            draft = replace(draft, **{stage.name: result})
    report.passed = True
    report.reason = None
    timed = draft.retime
    return SafePlan(t=timed.t, q=timed.q, qd=timed.qd, qdd=timed.qdd, s=timed.s, weights=draft.projection.weights,
                    report=report)
