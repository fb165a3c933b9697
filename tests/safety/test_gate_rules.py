"""Every rule of the verify-plan gate (``safety/gate.py``), pinned by a single-fault test.

Each test edits ONE thing of an accepted plan file (or of the judging config) and asserts that
the gate refuses naming exactly that rule's check, and that the unedited file, or the edit kept
within its bound, passes. The stage-6 checks the gate runs on each segment (``verify.*``) are
pinned one by one in ``tests/safety/test_safety_rules.py``; here only that the gate runs them.

=====================================  ===================================  ======================================
rule                                   failed check                         test
=====================================  ===================================  ======================================
file size bound (before reading)       gate.file_bytes                      test_file_bytes_bound
point count bound                      gate.points                          test_points_bound
longest segment <= max_duration        gate.duration                        test_duration_bound
recorded config not looser (each       gate.recorded_config (names field)   test_recorded_config_looser[field],
field, unknown / missing / NaN)                                             test_recorded_config_malformed[case],
                                                                            test_recorded_config_names_every_difference
written qd = FD of q (tolerance)       gate.velocity_consistency            test_velocity_consistency
written qdd = FD of qd                 gate.acceleration_consistency        test_acceleration_consistency
written qd / qdd within Franka         gate.written_velocity_ratio, ..acc.  test_written_ratio[velocity|acceleration]
written qd / qdd zero at both ends     gate.written_end_velocity, ..acc.    test_written_end[velocity|acceleration-first|last]
q(0) = measured robot state            gate.measured_start                  test_measured_start
segment has a usable start state       gate.segment                         test_segment_without_start_state
stage 6 on every segment               verify.*                             test_stage_six_runs_in_the_gate
task checks (caller-supplied)          task.<name>                          test_task_check_runs_when_declared
=====================================  ===================================  ======================================
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety import SafetyConfig, make_safe, write_plan
from deepmp_edge.safety.gate import LOOSER_IF_LARGER, LOOSER_IF_SMALLER, gate_plan_file
from deepmp_edge.sim.dome import contact_pose, reach

SAFETY = SafetyConfig()
LIM = load_panda().limits


@pytest.fixture(scope="module")
def plan_doc(scene, tmp_path_factory):
    """(path, parsed JSON) of an accepted plan file: a short RTP reach from HOME down onto the
    dome's rim (~1 s, so that the ~100 gate runs here stay fast)."""
    cfg = promp.ProMPConfig.for_task("rtp")
    goal = HOME + 0.4 * (contact_pose(0.002) - HOME)
    plan = make_safe(promp.trajectory_to_weights(reach(goal), cfg), HOME, scene, "rtp", SAFETY, cfg)
    path = tmp_path_factory.mktemp("gate-rules") / "plan.json"
    write_plan(path, plan, {"model": "test"})
    return path, json.loads(path.read_text())


def points(d: dict) -> list:
    return d["trajectory"]["points"] if "trajectory" in d else d["points"]


def report_of(d: dict) -> dict:
    return d["metadata"]["safety_report"] if "metadata" in d else d["safety_report"]


def edited(plan_doc, tmp_path, fn) -> str:
    d = json.loads(json.dumps(plan_doc[1]))
    fn(d)
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(d))
    return p


def failed(res) -> set:
    return {c.name for c in res.report.failed()}


def judge(path, scene, config=SAFETY, **kw):
    return gate_plan_file(path, scene, config, **kw)


def test_the_unedited_file_passes(plan_doc, scene):
    res = judge(plan_doc[0], scene, start_state=HOME)
    assert res.passed and not failed(res) and res.report.reason is None
    names = {c.name for c in res.report.checks}
    assert {"gate.file_bytes", "gate.points", "gate.duration", "gate.recorded_config", "gate.measured_start",
            "verify.jerk_ratio"} <= names


def test_file_bytes_bound(plan_doc, scene):
    size = plan_doc[0].stat().st_size
    res = judge(plan_doc[0], scene, SAFETY.with_(max_plan_bytes=size - 1))
    assert not res.passed and failed(res) == {"gate.file_bytes"} and "gate.file_bytes" in res.report.reason
    assert judge(plan_doc[0], scene, SAFETY.with_(max_plan_bytes=size)).passed


def test_points_bound(plan_doc, scene):
    n = len(points(plan_doc[1]))
    res = judge(plan_doc[0], scene, SAFETY.with_(max_plan_points=n - 1))
    assert failed(res) == {"gate.points"}
    assert judge(plan_doc[0], scene, SAFETY.with_(max_plan_points=n)).passed


def test_duration_bound(plan_doc, scene):
    """A judging max_duration below the plan's length refuses it (before any config comparison)."""
    t = points(plan_doc[1])[-1]["time_from_start"]
    duration = t.get("sec", t.get("secs", 0)) + 1e-9 * t.get("nanosec", t.get("nsecs", 0))
    res = judge(plan_doc[0], scene, SAFETY.with_(max_duration=duration - 0.01))
    assert failed(res) == {"gate.duration"}
    assert judge(plan_doc[0], scene, SAFETY).passed  # the default 30 s bound


@pytest.mark.parametrize("field", LOOSER_IF_LARGER + LOOSER_IF_SMALLER)
def test_recorded_config_looser(plan_doc, scene, tmp_path, field):
    """A plan recorded under a config looser in one field (x1.1 or x0.9) is refused naming it;
    one recorded stricter in that field passes."""
    looser = 1.1 if field in LOOSER_IF_LARGER else 0.9

    def record(factor):
        def fn(d):
            cfg = report_of(d)["config"]
            cfg[field] = cfg[field] * factor
        return fn

    res = judge(edited(plan_doc, tmp_path, record(looser)), scene)
    assert failed(res) == {"gate.recorded_config"}
    assert field in res.report.check("gate.recorded_config").detail
    assert judge(edited(plan_doc, tmp_path, record(1 / looser)), scene).passed


@pytest.mark.parametrize("case", ["unknown", "missing", "nan", "string"])
def test_recorded_config_malformed(plan_doc, scene, tmp_path, case):
    def fn(d):
        cfg = report_of(d)["config"]
        if case == "unknown":
            cfg["extra_margin"] = 1.0
        elif case == "missing":
            del cfg["indentation_limit"]
        elif case == "nan":
            cfg["indentation_limit"] = None  # JSON has no NaN: null is what a broken writer leaves
        else:
            cfg["indentation_limit"] = "0.008"

    res = judge(edited(plan_doc, tmp_path, fn), scene)
    assert failed(res) == {"gate.recorded_config"}


def test_recorded_config_names_every_difference(plan_doc, scene, tmp_path):
    """A missing field does not stop the comparison: a looser field after it is still named."""
    first, later = LOOSER_IF_LARGER[0], "indentation_limit"
    assert LOOSER_IF_LARGER.index(later) > 0

    def fn(d):
        cfg = report_of(d)["config"]
        del cfg[first]
        cfg[later] *= 1.1

    detail = judge(edited(plan_doc, tmp_path, fn), scene).report.check("gate.recorded_config").detail
    assert f"{first} not recorded" in detail and f"{later} " in detail


def _bump(n: int) -> np.ndarray:
    return np.sin(np.pi * np.arange(n) / (n - 1)) ** 2


def _edit_derivative(key: str, joint: int, offset: np.ndarray):
    def fn(d):
        for p, x in zip(points(d), offset):
            p[key][joint] += float(x)
    return fn


def test_velocity_consistency(plan_doc, scene, tmp_path):
    """Written velocities off by 2 % of the limit (smoothly, so their own differences stay
    consistent with the written accelerations): refused; off by 0.5 %: passes."""
    n = len(points(plan_doc[1]))
    for frac, ok in ((0.02, False), (0.005, True)):
        res = judge(edited(plan_doc, tmp_path, _edit_derivative("velocities", 0, frac * LIM.velocity[0] * _bump(n))), scene)
        assert res.passed if ok else failed(res) == {"gate.velocity_consistency"}


def test_acceleration_consistency(plan_doc, scene, tmp_path):
    n = len(points(plan_doc[1]))
    for frac, ok in ((0.02, False), (0.005, True)):
        res = judge(edited(plan_doc, tmp_path, _edit_derivative("accelerations", 0, frac * LIM.acceleration[0] * _bump(n))),
                    scene)
        assert res.passed if ok else failed(res) == {"gate.acceleration_consistency"}


@pytest.mark.parametrize("kind", ["velocity", "acceleration"])
def test_written_ratio(plan_doc, scene, tmp_path, kind):
    """Written values scaled to 1.05x / 0.95x Franka's limit at their peak, judged with a loose
    consistency tolerance (a neutral field) so that only the limit rule can refuse."""
    key, lim = ("velocities", LIM.velocity) if kind == "velocity" else ("accelerations", LIM.acceleration)
    written = np.array([p[key] for p in points(plan_doc[1])])
    ratio = float(np.max(np.abs(written) / lim))
    loose = SAFETY.with_(derivative_tolerance=10.0)

    def scaled(target):
        def fn(d):
            for p in points(d):
                p[key] = [x * target / ratio for x in p[key]]
        return fn

    res = judge(edited(plan_doc, tmp_path, scaled(1.05)), scene, loose)
    assert failed(res) == {f"gate.written_{kind}_ratio"}
    assert judge(edited(plan_doc, tmp_path, scaled(0.95)), scene, loose).passed


@pytest.mark.parametrize("kind", ["velocity", "acceleration"])
@pytest.mark.parametrize("end", [0, -1])
def test_written_end(plan_doc, scene, tmp_path, kind, end):
    """A written velocity of 2 mrad/s (acceleration 0.8 rad/s^2) at the first / last point. The
    velocity's neighbour acceleration is edited to match (the central difference of the written
    velocities there changes by value / 2 dt), so only the end rule is broken."""
    key, bad, good = ("velocities", 2e-3, 0.5e-3) if kind == "velocity" else ("accelerations", 0.8, 0.3)

    def at_end(value):
        def fn(d):
            pts = points(d)
            old = pts[end][key][0]
            pts[end][key][0] = value
            if kind == "velocity":  # keep qdd[1] (qdd[-2]) the central difference of the written qd
                pts[1 if end == 0 else -2]["accelerations"][0] += (value - old) / (2e-3) * (-1 if end == 0 else 1)
        return fn

    res = judge(edited(plan_doc, tmp_path, at_end(bad)), scene)
    assert failed(res) == {f"gate.written_end_{kind}"}
    assert judge(edited(plan_doc, tmp_path, at_end(good)), scene).passed


def test_measured_start(plan_doc, scene):
    start = HOME.copy()
    start[4] += 10 * SAFETY.start_tolerance
    assert failed(judge(plan_doc[0], scene, start_state=start)) == {"gate.measured_start"}
    start[4] = HOME[4] + 0.5 * SAFETY.start_tolerance
    assert judge(plan_doc[0], scene, start_state=start).passed


def test_segment_without_start_state(plan_doc, scene, tmp_path):
    def fn(d):
        report_of(d)["start_state"] = report_of(d)["start_state"][:6]

    res = judge(edited(plan_doc, tmp_path, fn), scene)
    assert failed(res) == {"gate.segment"}


def test_stage_six_runs_in_the_gate(plan_doc, scene, tmp_path):
    """A 2 mrad position step with consistent written derivatives left as they were: the gate's
    own checks pass and stage 6 refuses (finite differences of the positions)."""
    n = len(points(plan_doc[1]))

    def step(d):
        for p in points(d)[n // 2 :]:
            p["positions"][0] += 0.002

    res = judge(edited(plan_doc, tmp_path, step), scene, SAFETY.with_(derivative_tolerance=10.0))
    bad = failed(res)
    assert bad and all(b.startswith("verify.") for b in bad) and "verify.jerk_ratio" in bad


def test_task_check_runs_when_declared(plan_doc, scene, tmp_path):
    calls = []

    def task_check(meta, arrays, scene_):
        calls.append(meta.get("task"))
        return [("goal_distance", 0.01, 0.004, False, "m")]

    def declare(d):
        (d["metadata"] if "metadata" in d else d)["task"] = "rtp"

    res = judge(edited(plan_doc, tmp_path, declare), scene, task_check=task_check)
    bad = failed(res)
    assert len(bad) == 1 and bad.pop().endswith("goal_distance") and calls == ["rtp"]
    calls.clear()
    assert judge(plan_doc[0], scene, task_check=task_check).passed and calls == []  # no task declared
