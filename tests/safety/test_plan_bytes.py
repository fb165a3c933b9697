"""Plan files written straight from the arrays (plan_io.plan_bytes, plan_document; plan_file's
plans_json, plans_document) against the reference writer: the point-by-point ``plan_to_dict``
of before, ``validate_plan_dict`` on its dicts, then ``json.dumps(d, allow_nan=False,
separators=(",", ":"))``. The same bytes for real plans (an exam, a reach) and for edge cases,
and the same error, type and message, for every plan the reference refuses."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.io.files import jsonable
from deepmp_edge.planning import plan_file
from deepmp_edge.safety import plan_encode, plan_io
from deepmp_edge.safety.plan_schema import FORMAT, FORMAT_VERSION, FRAME_ID, validate_plan_dict


def _untimed(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "durations_ms"}


def reference_dict(plan, extra=None, timings=False) -> dict:
    """plan_io.plan_to_dict as it was before the bulk writer (a dict per point, float() each time)."""
    extra = dict(extra or {})
    clash = sorted(set(extra) & {"safety_report"})
    if clash:
        raise ValueError(f"extra: keys {clash} are reserved by the plan format")
    lengths = {len(plan.t), len(plan.q), len(plan.qd), len(plan.qdd)}
    if len(lengths) != 1:
        raise ValueError(f"plan: t, q, qd and qdd differ in length ({sorted(lengths)})")
    rows = [np.asarray(a).astype(np.float64, copy=False).tolist() for a in (plan.q, plan.qd, plan.qdd)]
    points = []
    for ti, qi, vi, ai in zip(plan.t, *rows):
        ns = int(round(float(ti) * 1e9))
        points.append({"positions": qi, "velocities": vi, "accelerations": ai, "effort": [],
                       "time_from_start": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}})
    report = plan.report.to_dict()
    meta = {"safety_report": _untimed(report)}
    meta.update(jsonable(extra))
    out = {"format": FORMAT, "format_version": FORMAT_VERSION,
           "trajectory": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": FRAME_ID},
                          "joint_names": list(JOINT_NAMES), "points": points},
           "metadata": meta}
    for seg in meta.get("segments", []) or []:
        if isinstance(seg, dict) and isinstance(seg.get("safety_report"), dict):
            seg["safety_report"] = _untimed(seg["safety_report"])
    if timings:
        out["timings"] = {"durations_ms": report.get("durations_ms", {})}
    return out


def reference_document(plan, extra=None, timings=False) -> dict:
    d = reference_dict(plan, extra, timings)
    validate_plan_dict(d)
    return d


def reference_bytes(plan, extra=None, timings=False) -> bytes:
    d = reference_document(plan, extra, timings)
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def outcome(f, *args, **kw):
    try:
        return ("ok", f(*args, **kw))
    except Exception as exc:  # noqa: BLE001 - the error itself is compared
        return ("error", type(exc), str(exc))


# --- real plans ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def planned():
    from deepmp_edge.planning.exam import plan_exam
    from deepmp_edge.planning.planner import Planner
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rgb, depth = render_scene(Phantom(0.43, -0.02, 0.5), np.random.default_rng(404))
    planner = Planner(threads=1)
    exam = plan_exam(planner, rgb, depth, allow_partial=True)
    return SimpleNamespace(exam=exam, reach=planner.plan(rgb, depth, task="rtp"))


def test_an_exam_file_is_the_reference_file_byte_for_byte(planned, monkeypatch):
    exam = planned.exam
    timeline, segments = plan_file.concatenate(exam.segments)
    extra = {"task": "exam", "segments": segments, "skipped": list(exam.skipped), "exam": exam.summary()}
    want = reference_bytes(timeline, extra)
    assert len(exam.segments) > 1 and len(timeline.t) > 20_000
    # the points the exam really has: values under 1e-4 (repr's exponents), both signs of zero
    x = np.abs(np.concatenate([timeline.q, timeline.qd, timeline.qdd]))
    assert ((x > 0) & (x < 1e-5)).any() and ((x >= 1e-5) & (x < 1e-4)).any()
    assert plan_file.plans_document(exam.segments, exam.skipped, exam=exam.summary()) == json.loads(want)
    monkeypatch.setattr(plan_io, "plan_json", lambda d: pytest.fail("the dicts were written"))
    assert plan_file.plans_json(exam.segments, exam.skipped, exam=exam.summary()) == want
    for timings in (False, True):
        assert plan_io.plan_bytes(timeline, extra, timings) == reference_bytes(timeline, extra, timings)


def test_a_reach_file_is_the_reference_file_byte_for_byte(planned, tmp_path):
    reach = planned.reach
    want = reference_bytes(reach.safe, reach.extra())
    assert plan_file.plans_json([reach]) == want
    assert plan_io.plan_json(plan_file.plans_document([reach])) == want
    plan_file.write_plans(tmp_path / "a.json", [reach])
    plan_io.write_plan(tmp_path / "b.json", reach.safe, reach.extra())
    assert (tmp_path / "a.json").read_bytes() == want == (tmp_path / "b.json").read_bytes()


# --- edge cases ---------------------------------------------------------------------------


class Report:
    def __init__(self, task="rtp", extra=None):
        self.d = {"task": task, "passed": True, "checks": [{"name": "x", "value": 2.5e-05}],
                  "config": {"a": 1e-7}, "start_state": [0.0] * 7, "durations_ms": {"x": 1.5}, **(extra or {})}

    def to_dict(self):
        return dict(self.d)


def _plan(k=300, seed=0, dtype=np.float64, t=None):
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.integers(-12, 3, (3, k, 7))  # every decade from 1e-12 (repr's exponents) to 1e2
    q, qd, qdd = (rng.normal(size=(k, 7)) * s for s in scale)
    q[0, 0], q[1, 1], qd[2, :] = -0.0, 0.0, -0.0
    qdd[3, :] = [1e-4, -1e-4, 9.999999999999999e-05, 1e-05, 5e-324, -1e-10, 1.5e-7]
    qdd[4, :] = [1e15, -9.999999999999998e14, 123456789.125, 1.0, 100.0, 1e-3, 0.1]
    times = np.arange(k) * 1e-3 if t is None else t
    return SimpleNamespace(t=np.asarray(times, dtype=dtype), q=q.astype(dtype), qd=qd.astype(dtype),
                           qdd=qdd.astype(dtype), report=Report())


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_every_notation_and_both_zeros_are_written_as_json_writes_them(seed, dtype, monkeypatch):
    plan = _plan(seed=seed, dtype=dtype)
    want = reference_bytes(plan, {"model": "m\u00e9", "w": np.arange(3.0)}, timings=True)
    monkeypatch.setattr(plan_io, "plan_json", lambda d: pytest.fail("the dicts were written"))
    assert plan_io.plan_bytes(plan, {"model": "m\u00e9", "w": np.arange(3.0)}, timings=True) == want
    assert b"-0.0," in want and b"e-05" in want and b"e-07" in want and b"e-10" in want
    assert (b"5e-324" in want) == (dtype is np.float64)


def test_times_round_half_to_even_as_round_does():
    ties = np.arange(50) * 1e-3 + np.array([0.0, 5e-10, 1.5e-9, 2.5e-9, 1e-9] * 10)
    plan = _plan(k=50, t=ties)
    assert plan_io.plan_bytes(plan) == reference_bytes(plan)
    assert plan_io.plan_to_dict(plan) == reference_dict(plan)


def test_values_beyond_1e16_take_the_dict_path_and_the_same_bytes():
    plan = _plan(k=40)
    plan.qdd[5, 2], plan.qd[6, 0] = 1e16, -3.5e20
    assert plan_encode.points_json(*plan_io.point_arrays(plan)) is None
    assert plan_io.plan_bytes(plan) == reference_bytes(plan)


def _exam_extra(k):
    seg = {"safety_report": {"task": "rtp", "start_state": [0.0] * 7, "durations_ms": {"a": 1.0}}}
    return {"task": "exam", "segments": [{**seg, "start_index": 0, "end_index": 10},
                                         {**seg, "start_index": 10, "end_index": k - 1}]}


def _set(attr, index, value):
    def f(plan):
        getattr(plan, attr)[index] = value
        return plan
    return f


CASES = {
    "nan position": _set("q", (7, 3), np.nan),
    "inf velocity": _set("qd", (0, 0), -np.inf),
    "nan acceleration last": _set("qdd", (-1, 6), np.nan),
    "nan time": _set("t", 5, np.nan),
    "inf time": _set("t", 5, np.inf),
    "huge time": _set("t", 5, 1e12),
    "huge last time": _set("t", -1, 1e12),  # 10**21 ns: beyond int64, fine for Python's ints
    "time repeated": _set("t", 5, 4e-3),
    "time back": _set("t", 9, 1e-3),
    "negative time": _set("t", 0, -1e-3),
    "same ns": _set("t", 1, 1e-10),
    "lengths": lambda p: SimpleNamespace(**{**vars(p), "qd": p.qd[:-1]}),
    "six joints": lambda p: SimpleNamespace(**{**vars(p), "q": p.q[:, :6]}),
    "one point": lambda p: SimpleNamespace(**{k: (v[:1] if isinstance(v, np.ndarray) else v) for k, v in vars(p).items()}),
    "int arrays": lambda p: SimpleNamespace(**{**vars(p), "q": np.ones((len(p.t), 7), dtype=int)}),
    "lists": lambda p: SimpleNamespace(**{**vars(p), "q": p.q.tolist(), "t": p.t.tolist()}),
    "task": lambda p: SimpleNamespace(**{**vars(p), "report": Report(task="reach")}),
    "nan in the report": lambda p: SimpleNamespace(**{**vars(p), "report": Report(extra={"v": math.nan})}),
}
EXTRAS = {
    "reserved key": {"safety_report": 1},
    "nan in extra": {"x": float("nan")},
    "unencodable extra": {"o": object()},
    "exam segments short": _exam_extra(20),
    "exam": _exam_extra(60),
}


@pytest.mark.parametrize("case", sorted(CASES) + sorted(EXTRAS))
def test_every_plan_is_written_or_refused_as_the_reference_does(case):
    plan = _plan(k=60, seed=3)
    plan = CASES[case](plan) if case in CASES else plan
    extra = EXTRAS.get(case, {"model": "m"})
    if case.startswith("exam"):
        plan.report = Report(task="exam")
    want = outcome(reference_bytes, plan, extra)
    assert outcome(plan_io.plan_bytes, plan, extra) == want
    assert outcome(plan_io.plan_document, plan, extra) == outcome(reference_document, plan, extra)
    if case in ("nan position", "time back", "six joints", "lengths", "nan time", "exam segments short"):
        assert want[0] == "error"  # the cases do test a refusal
    if case in ("exam", "int arrays", "lists", "huge last time"):
        assert want[0] == "ok"


def test_without_msgspec_the_dicts_are_written(monkeypatch):
    monkeypatch.setattr(plan_encode, "msgspec", None)
    plan = _plan(k=100, seed=5)
    assert plan_io.plan_bytes(plan) == reference_bytes(plan)
