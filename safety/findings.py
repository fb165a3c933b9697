"""What stage 3 collects while it runs: its checks in order and its refusals (local to one call)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.safety.report import Check

__all__ = ["Findings", "first_index"]


def first_index(mask: np.ndarray) -> int | None:
    """Index of the first True of ``mask`` (K,), or None."""
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


@dataclass
class Findings:
    """Stage 3's checks and (refusal class, reason) pairs; ``phases`` (K,) name the check poses."""

    phases: np.ndarray
    checks: list = field(default_factory=list)
    refusals: list = field(default_factory=list)

    def add(self, name: str, value: float, limit: float, passed: bool, detail: str = "") -> None:
        self.checks.append(Check(name, float(value), float(limit), bool(passed), detail))

    def where(self, k: int | None) -> str:
        return "" if k is None else f"first at check {k} (phase {self.phases[k]:.4f})"
