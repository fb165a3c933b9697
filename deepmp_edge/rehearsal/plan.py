"""The one place the rehearsal reads a plan: what :func:`deepmp_edge.safety.read_plan` returns -> arrays.

Plan files are read only through :func:`deepmp_edge.safety.plan_io.read_plan_arrays` (the
checks of :func:`deepmp_edge.safety.read_plan`, the points decoded in bulk); :func:`plan_timeline`
is the adapter from a ``read_plan`` dict to the rehearsal's arrays, so a change of the file
layout is absorbed here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepmp_edge.core.errors import InputError
from deepmp_edge.safety.plan_io import plan_arrays, plan_metadata, read_plan_arrays

__all__ = ["PlanTimeline", "Segment", "plan_timeline", "load_plan"]


@dataclass(frozen=True)
class Segment:
    """Samples ``start``..``end`` (inclusive) of a plan; ``task`` is 'rtp', 'wpp' or 'transfer'."""

    index: int
    task: str
    start: int
    end: int
    model: str | None = None


@dataclass(frozen=True)
class PlanTimeline:
    """A plan as arrays.

    Attributes
    ----------
    t : array (K,), seconds from the start, strictly increasing
    q, qd : arrays (K, 7), joint positions (rad) and velocities (rad/s)
    segments : tuple of Segment covering 0..K-1 (consecutive segments share their junction)
    task : 'rtp', 'wpp', 'transfer' or 'exam'
    model : the model of a single-segment plan (None for an exam or a geometric segment)
    config : dict or None, the safety config the plan records (``safety_report.config``): it
        names the contact controller the robot has to run and the rehearsal's force limit
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    segments: tuple
    task: str
    model: str | None = None
    config: dict | None = None

    @property
    def models(self) -> list[str]:
        return [s.model for s in self.segments if s.model and s.model != "transfer"]


def plan_timeline(plan: dict) -> PlanTimeline:
    """Extract (t, q, qd, segments) from a plan dict as returned by ``safety.read_plan``.

    The arrays come from ``safety.plan_io.plan_arrays`` (so they follow the plan-file layout,
    ROS 1 or ROS 2 ``JointTrajectory``). An exam's ``segments`` give the per-segment sample ranges.
    """
    a = plan_arrays(plan)
    return _timeline(np.asarray(a.t, dtype=float), np.asarray(a.q, dtype=float), np.asarray(a.qd, dtype=float),
                     plan_metadata(plan))


def _timeline(t: np.ndarray, q: np.ndarray, qd: np.ndarray, meta: dict) -> PlanTimeline:
    if q.ndim != 2 or q.shape[1] != 7 or qd.shape != q.shape or len(t) < 2 or t.shape != (len(q),):
        raise InputError(f"plan: expected at least 2 points of 7 joint positions and velocities, got {q.shape}")
    if not np.all(np.diff(t) > 0):
        raise InputError("plan: times must increase strictly")
    report = meta.get("safety_report") or {}
    task = str(meta.get("task") or report.get("task") or "unknown")
    segs = meta.get("segments")
    if isinstance(segs, list) and segs:
        segments = tuple(
            Segment(k, str(s.get("task") or (s.get("safety_report") or {}).get("task") or "segment"),
                    int(s["start_index"]), int(s["end_index"]), s.get("model"))
            for k, s in enumerate(segs)
        )
        task = "exam"
    else:
        segments = (Segment(0, task, 0, len(t) - 1, meta.get("model")),)
    config = report.get("config") if isinstance(report.get("config"), dict) else None
    return PlanTimeline(t - t[0], q, qd, segments, task, meta.get("model"), config)


def load_plan(path: str | Path) -> PlanTimeline:
    """Read a plan file through ``safety.plan_io.read_plan_arrays`` (``read_plan``'s checks, the
    points decoded in bulk) and adapt it."""
    doc, a = read_plan_arrays(path)
    return _timeline(np.asarray(a.t, dtype=float), np.asarray(a.q, dtype=float), np.asarray(a.qd, dtype=float),
                     plan_metadata(doc))
