"""Writing planner results: one segment, or a whole examination, as one plan file.

A single segment is written by :func:`deepmp_edge.safety.write_plan` (ROS ``JointTrajectory``-shaped JSON
with the safety report) plus the planner's extra keys. An examination concatenates its segments
on one timeline (each starts at rest where the previous ended, so the junction sample is shared)
and records each segment's extra keys, sample range and full safety report under ``segments``;
the top-level report lists every segment's checks, prefixed ``segNN.``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from deepmp_edge import safety
from deepmp_edge.io.outputs import Staged

__all__ = ["write_plans", "plans_document", "plans_json", "concatenate"]


@dataclass(frozen=True)
class _Timeline:
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    report: object


def concatenate(plans: Sequence[object]) -> tuple[_Timeline, list[dict]]:
    """One timeline from consecutive segments, and the per-segment records.

    Returns
    -------
    timeline : object with t (K,), q, qd, qdd (K, 7) and a combined ``report``
    segments : list of dict (extra keys, ``start_index``, ``end_index``, ``safety_report``)
    """
    ts, qs, vs, accs, segs = [], [], [], [], []
    offset, start = 0.0, 0
    first = plans[0].safe.report
    combined = safety.SafetyReport(task="exam", config=first.config, start_state=first.start_state)
    for k, p in enumerate(plans):
        s = p.safe
        if k > 0:
            gap = float(np.max(np.abs(s.q[0] - qs[-1][-1])))
            if gap > 1e-6:
                raise ValueError(f"segment {k} starts {gap:.2e} rad away from where segment {k - 1} ends")
        skip = 1 if k > 0 else 0
        ts.append(s.t[skip:] + offset)
        qs.append(s.q[skip:])
        vs.append(s.qd[skip:])
        accs.append(s.qdd[skip:])
        end = start + len(s.t) - 1  # segments share their junction sample
        segs.append(p.extra() | {"start_index": start, "end_index": end, "safety_report": s.report.to_dict()})
        for c in s.report.checks:
            combined.add(f"seg{k:02d}.{c.name}", c.value, c.limit, c.passed, c.detail)
        offset = float(ts[-1][-1])
        start = end
    combined.passed = all(p.safe.report.passed for p in plans)
    timeline = _Timeline(np.concatenate(ts), np.concatenate(qs), np.concatenate(vs), np.concatenate(accs), combined)
    return timeline, segs


def _whole(plans: Sequence[object], skipped: Sequence[dict], exam: dict | None) -> tuple[object, dict]:
    """The plan (a segment's SafePlan, or the exam's timeline) and extra keys of the file."""
    if not plans:
        raise ValueError("plans: expected at least one segment")
    if len(plans) == 1 and not skipped and exam is None:
        return plans[0].safe, plans[0].extra()
    timeline, segments = concatenate(plans)
    extra = {"task": "exam", "segments": segments, "skipped": list(skipped)}
    if exam is not None:
        extra["exam"] = exam
    return timeline, extra


def plans_document(plans: Sequence[object], skipped: Sequence[dict] = (), timings: bool = False,
                   exam: dict | None = None) -> dict:
    """The plan-file dict of one segment, or of an examination's segments and left-out wedge paths.

    ``exam`` (:meth:`deepmp_edge.planning.exam.Exam.summary`) marks the file as an exam and is
    recorded under ``exam`` (expected wedges, coverage, its checks), for ``verify-plan``.

    Deterministic for identical inputs (stage durations only under ``timings``, apart). Validated
    (:func:`deepmp_edge.safety.plan_io.plan_document`: the points checked on their arrays).
    """
    plan, extra = _whole(plans, skipped, exam)
    return safety.plan_io.plan_document(plan, extra, timings)


def plans_json(plans: Sequence[object], skipped: Sequence[dict] = (), timings: bool = False,
               exam: dict | None = None) -> bytes:
    """The plan file's bytes, ``plan_json(plans_document(...))`` (the same bytes, the same errors),
    written from the trajectory arrays without the point dicts
    (:func:`deepmp_edge.safety.plan_io.plan_bytes`): a 57 s exam in a fraction of the time."""
    plan, extra = _whole(plans, skipped, exam)
    return safety.plan_io.plan_bytes(plan, extra, timings)


def write_plans(path: str | Path, plans: Sequence[object], skipped: Sequence[dict] = (), timings: bool = False,
                exam: dict | None = None) -> None:
    """Write one segment, or an examination's segments (and the wedge paths it left out), atomically."""
    data = plans_json(plans, skipped, timings, exam)
    with Staged() as st:
        st.write_bytes(path, data)
        st.commit()
