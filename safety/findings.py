"""The one interface of the safety stages: a stage is a small object whose ``run(draft)`` returns
a :class:`StageOutcome` (its result, its checks in order, its corrections, its refusal) and writes
nowhere. :func:`deepmp_edge.safety.pipeline.make_safe` alone assembles the
:class:`~deepmp_edge.safety.report.SafetyReport` from the outcomes and raises the refusal
(:func:`record`); the older entry points (``check_collisions``, ``retime``, ``verify_plan``) do
the same for one stage.

Stages, in order (``name`` is also the stage's key in the report's durations)::

    StartStage       'start'       safety.start        -> StartResult
    ProjectionStage  'projection'  safety.projection   -> ProjectionResult
    CollisionStage   'collision'   safety.collision    -> CollisionResult
    RetimeStage      'retime'      safety.retime       -> TimedTrajectory
    VerifyStage      'verify'      safety.verify       -> None
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import JointLimits

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import Check, SafetyReport
from deepmp_edge.safety.scene import Scene

__all__ = ["Draft", "Findings", "Stage", "StageOutcome", "first_index", "record"]


def first_index(mask: np.ndarray) -> int | None:
    """Index of the first True of ``mask`` (K,), or None."""
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


@dataclass(frozen=True)
class StageOutcome:
    """What a safety stage found: its result, its checks in order, and its refusal if any.

    Attributes
    ----------
    result : object
        The stage's output for the next stages (None when it refused).
    checks : tuple of Check
    refusal : (PlanRefused subclass, one-line reason) or None
    corrections : dict
        What the stage changed (sizes, rad), in the order the report lists them.
    """

    result: object
    checks: tuple
    refusal: tuple | None
    corrections: dict = field(default_factory=dict)


@dataclass
class Findings:
    """What one stage collects while it runs (local to one call): checks, corrections and
    (refusal class, reason) pairs; ``phases`` (K,) name the check poses where a stage has them."""

    phases: np.ndarray | None = None
    checks: list = field(default_factory=list)
    refusals: list = field(default_factory=list)
    corrections: dict = field(default_factory=dict)

    def add(self, name: str, value: float, limit: float, passed: bool, detail: str = "") -> None:
        self.checks.append(Check(name, float(value), float(limit), bool(passed), detail))

    def refuse(self, cls: type, reason: str) -> None:
        self.refusals.append((cls, reason))

    def where(self, k: int | None) -> str:
        return "" if k is None else f"first at check {k} (phase {self.phases[k]:.4f})"

    def outcome(self, result: object) -> StageOutcome:
        """The stage's outcome: ``result``, or no result and the first refusal."""
        refusal = self.refusals[0] if self.refusals else None
        return StageOutcome(None if refusal else result, tuple(self.checks), refusal, dict(self.corrections))


def record(outcome: StageOutcome, report: SafetyReport) -> Any:
    """Add ``outcome``'s checks and corrections to ``report``; raise its refusal, else return its result."""
    report.checks.extend(outcome.checks)
    report.corrections.update(outcome.corrections)
    if outcome.refusal is not None:
        cls, reason = outcome.refusal
        raise cls(reason, report)
    return outcome.result


@dataclass(frozen=True)
class Draft:
    """A plan on its way through the stages: the inputs, and each stage's result once it ran.

    Attributes
    ----------
    weights : array, shape (7 * N,), the model's weights (a trajectory input already fitted)
    start_state : array, shape (7,)
    scene, task, config, promp_config, limits : as for :func:`~deepmp_edge.safety.pipeline.make_safe`
    weight_cov : array, shape (7 * N, 7 * N), or None
    start, projection, collision, retime : the results of the stages of those names (None before)
    """

    weights: np.ndarray
    start_state: np.ndarray
    scene: Scene
    task: str
    config: SafetyConfig
    promp_config: ProMPConfig
    limits: JointLimits
    weight_cov: np.ndarray | None = None
    start: Any = None
    projection: Any = None
    collision: Any = None
    retime: Any = None


class Stage(Protocol):
    """A safety stage: ``run`` reads a :class:`Draft` and returns a :class:`StageOutcome`."""

    name: str

    def run(self, draft: Draft) -> StageOutcome: ...
