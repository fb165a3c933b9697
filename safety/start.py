"""Stage 1: make the trajectory start where the robot is, by Gaussian conditioning on q(0).

The predicted weights are the mean of a Gaussian prior over weights: the model card's
test-residual covariance when given (it says which weight directions the model gets wrong), or
an isotropic prior ``prior_std**2 * I`` (then conditioning is the minimum-norm weight change).
Conditioning on q(0) = start with a near-zero observation variance moves the mean so that the
trajectory starts exactly at the robot's state (:func:`deepmp_edge.core.promp.condition`).
:class:`StartStage` is stage 1 behind the stages' interface (:mod:`deepmp_edge.safety.findings`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig

from deepmp_edge.safety.findings import Draft, Findings, StageOutcome
from deepmp_edge.safety.report import StartStateRefusal

__all__ = ["StartResult", "StartStage", "condition_on_start", "check_start_state"]

#: Observation variance of the start constraint, rad^2 (a hard constraint in practice).
START_OBS_VAR = 1e-12


@dataclass(frozen=True)
class StartResult:
    """Conditioned weights and how far they moved.

    Attributes
    ----------
    weights : array, shape (7 * N,)
    deviation : array, shape (7,)
        q(0) of the prediction minus the start state, rad.
    max_change : float
        Largest joint change conditioning made anywhere on the 150-sample trajectory, rad.
    prior : str
        'model-card covariance' or 'isotropic'.
    """

    weights: np.ndarray
    deviation: np.ndarray
    max_change: float
    prior: str


def check_start_state(start_state: np.ndarray, lower: np.ndarray, upper: np.ndarray, margin: float) -> str | None:
    """Why ``start_state`` cannot start a plan (outside limits minus margin), or None."""
    lo, hi = lower + margin, upper - margin
    bad = np.flatnonzero((start_state < lo) | (start_state > hi))
    if len(bad) == 0:
        return None
    j = int(bad[0])
    return (
        f"start_state joint {j + 1} = {start_state[j]:.4f} rad lies outside its limits minus the "
        f"{margin} rad margin [{lo[j]:.4f}, {hi[j]:.4f}]"
    )


def condition_on_start(
    weights: np.ndarray,
    start_state: np.ndarray,
    config: ProMPConfig,
    weight_cov: np.ndarray | None = None,
    prior_std: float = 0.1,
) -> StartResult:
    """Condition the weight Gaussian N(weights, cov) on q(0) = ``start_state``.

    Parameters
    ----------
    weights : array, shape (7 * N,)
    start_state : array, shape (7,)
    weight_cov : array, shape (7 * N, 7 * N), optional
        Symmetric positive semi-definite prior covariance; isotropic ``prior_std**2`` if None.

    Returns
    -------
    StartResult
    """
    z0 = np.zeros(1)
    q0 = promp.weights_to_trajectory(weights, config, z=z0)[0]
    if weight_cov is None:
        cov, prior = (prior_std**2) * np.eye(config.n_weights), "isotropic"
    else:
        # a small isotropic floor keeps q(0) reachable when the card's covariance is rank-deficient
        cov = 0.5 * (weight_cov + weight_cov.T) + (1e-3 * prior_std) ** 2 * np.eye(config.n_weights)
        prior = "model-card covariance"
    dist = promp.ProMPDistribution(mean=weights, cov=cov, config=config)
    mean = promp.condition_mean(dist, 0.0, start_state, obs_var=START_OBS_VAR)  # the covariance is not needed
    before = promp.weights_to_trajectory(weights, config)
    after = promp.weights_to_trajectory(mean, config)
    return StartResult(
        weights=mean,
        deviation=q0 - start_state,
        max_change=float(np.max(np.abs(after - before))),
        prior=prior,
    )


@dataclass(frozen=True)
class StartStage:
    """Stage 1: the start state inside its limits, then the weights conditioned on it; refuses
    a prediction starting more than ``max_start_deviation`` from the robot's state."""

    name: ClassVar[str] = "start"

    def run(self, draft: Draft) -> StageOutcome:
        config, lim, start = draft.config, draft.limits, draft.start_state
        found = Findings()
        why = check_start_state(start, lim.lower, lim.upper, config.position_margin)
        if why is not None:
            found.add("start.within_limits", 0.0, 1.0, False, why)
            found.refuse(StartStateRefusal, why)
            return found.outcome(None)
        cond = condition_on_start(draft.weights, start, draft.promp_config, draft.weight_cov, config.prior_std)
        dev = float(np.max(np.abs(cond.deviation)))
        found.corrections["start_deviation"] = cond.deviation.tolist()
        found.corrections["start_max_change"] = cond.max_change
        found.corrections["start_prior"] = cond.prior
        ok = dev <= config.max_start_deviation
        found.add("start.deviation", dev, config.max_start_deviation, ok,
                  f"max |q_pred(0) - start| before conditioning, rad ({cond.prior} prior)")
        if not ok:
            found.refuse(StartStateRefusal, f"predicted trajectory starts {dev:.3f} rad from the robot's state "
                                            f"(bound {config.max_start_deviation} rad)")
        return found.outcome(cond)
