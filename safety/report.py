"""What the safety stage measured and decided: checks, corrections, durations, and refusals.

Every check records its measured value beside its limit, so a plan file explains itself. A refusal
is a typed exception (:class:`PlanRefused` and one subclass per cause) carrying the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any
from deepmp_edge.core.errors import Refusal

__all__ = [
    "Check",
    "SafetyReport",
    "PlanRefused",
    "StartStateRefusal",
    "JointLimitRefusal",
    "CollisionRefusal",
    "IndentationRefusal",
    "RetimingRefusal",
    "VerificationRefusal",
]


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if hasattr(v, "tolist"):
        return _jsonable(v.tolist())
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


@dataclass
class Check:
    """One measured quantity against its limit.

    Attributes
    ----------
    name : str
        Stable identifier, ``stage.quantity[.which]`` (e.g. ``collision.table.panda_link4_0``).
    value : float
        The measured value (the worst one over the trajectory).
    limit : float
        The bound it is held to; ``detail`` says whether it is a minimum or a maximum.
    passed : bool
    detail : str
        Human-readable context: units, direction, first offending sample.
    """

    name: str
    value: float
    limit: float
    passed: bool
    detail: str = ""

    def to_dict(self) -> dict:
        return _jsonable(
            {"name": self.name, "value": float(self.value), "limit": float(self.limit),
             "passed": bool(self.passed), "detail": self.detail}
        )

    @classmethod
    def from_dict(cls, d: dict) -> "Check":
        nan = float("nan")
        return cls(d["name"], nan if d["value"] is None else d["value"],
                   nan if d["limit"] is None else d["limit"], bool(d["passed"]), d.get("detail", ""))


@dataclass
class SafetyReport:
    """Everything the safety stage checked for one plan.

    Attributes
    ----------
    task : str
        'rtp' or 'wpp'.
    checks : list of Check
    corrections : dict
        Sizes of what the stage changed (start conditioning, projection), rad.
    durations : dict
        Milliseconds per stage.
    passed : bool
        True only when every stage ran and every check passed.
    reason : str or None
        One-line reason of a refusal.
    config : dict
        :meth:`SafetyConfig.to_dict` of the configuration used.
    start_state : list of float
        The robot state the plan must start from (7,).
    """

    task: str
    config: dict
    start_state: list = field(default_factory=list)
    checks: list = field(default_factory=list)
    corrections: dict = field(default_factory=dict)
    durations: dict = field(default_factory=dict)
    passed: bool = False
    reason: str | None = None

    def add(self, name: str, value: float, limit: float, passed: bool, detail: str = "") -> Check:
        c = Check(name, float(value), float(limit), bool(passed), detail)
        self.checks.append(c)
        return c

    def failed(self) -> list:
        return [c for c in self.checks if not c.passed]

    def check(self, name: str) -> Check:
        """The check called ``name`` (KeyError if absent)."""
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict:
        return _jsonable(
            {
                "task": self.task,
                "passed": bool(self.passed),
                "reason": self.reason,
                "start_state": list(self.start_state),
                "checks": [c.to_dict() for c in self.checks],
                "corrections": self.corrections,
                "durations_ms": self.durations,
                "config": self.config,
            }
        )

    @classmethod
    def from_dict(cls, d: dict) -> "SafetyReport":
        return cls(
            task=d["task"],
            config=dict(d.get("config", {})),
            start_state=list(d.get("start_state", [])),
            checks=[Check.from_dict(c) for c in d.get("checks", [])],
            corrections=dict(d.get("corrections", {})),
            durations=dict(d.get("durations_ms", {})),
            passed=bool(d.get("passed", False)),
            reason=d.get("reason"),
        )

    def summary(self) -> str:
        """A few human-readable lines."""
        head = "PASSED" if self.passed else f"REFUSED: {self.reason}"
        lines = [f"safety ({self.task}): {head}"]
        for c in self.checks:
            mark = "ok  " if c.passed else "FAIL"
            lines.append(f"  {mark} {c.name:<44} {c.value:>11.5g}  limit {c.limit:>10.5g}  {c.detail}")
        if self.durations:
            lines.append("  durations ms: " + ", ".join(f"{k} {v:.2f}" for k, v in self.durations.items()))
        return "\n".join(lines)


class PlanRefused(Refusal):
    """The safety stage refused a plan. ``report`` says what was measured; ``str(e)`` is one line."""

    stage = "safety"

    def __init__(self, reason: str, report: SafetyReport):
        reason = " ".join(str(reason).split())  # always one line
        super().__init__(reason)
        self.reason = reason
        self.report = report
        report.passed = False
        report.reason = f"{self.stage}: {reason}"

    def __str__(self) -> str:
        return f"{self.stage}: {self.reason}"


class StartStateRefusal(PlanRefused):
    """The start state is invalid, or the trajectory starts too far from it to condition."""

    stage = "start"


class JointLimitRefusal(PlanRefused):
    """The trajectory cannot be brought inside the joint limits by a small enough correction."""

    stage = "joint-limits"


class CollisionRefusal(PlanRefused):
    """A link comes closer to the table, the phantom or another link than its clearance."""

    stage = "collision"


class IndentationRefusal(PlanRefused):
    """The tactile finger presses deeper than allowed, touches too early, or lifts off (WPP)."""

    stage = "contact"


class RetimingRefusal(PlanRefused):
    """No time law satisfies the velocity, acceleration, speed and jerk limits."""

    stage = "retiming"


class VerificationRefusal(PlanRefused):
    """The independent re-check of the final 1 kHz trajectory failed."""

    stage = "verification"
