"""Tests that kill the mutants which survived ``make mutation`` (issue 16), one fault each.

Every test here was written against a surviving mutant of ``safety/`` and checked by applying
that mutant by hand (``mutmut apply``) to a private copy of the staged tree: red there, green on
the unmutated copy. Each asserts behaviour a user relies on (a refusal naming its rule, the value
and limit a report states, a malformed input refused by the right error), with the fault-free
twin accepted; ``benchmarks/results/mutation.md`` lists which mutant each one kills.

==========================================  ==================================================================
behaviour pinned                            test
==========================================  ==================================================================
task goal objects need 'task' and 'goal'    test_task_goal_from_dict_needs_both_task_and_goal
task checks report their value and limit    test_wedge_checks_report_the_value_and_limit_they_judge
a wedge that does not move is refused       test_a_wedge_that_does_not_move_has_no_contact_fraction
contact-fraction detail names the band      test_contact_fraction_detail_names_the_depth_band_in_mm
require records every check by name         test_require_records_every_check_and_names_the_first_failure
partial exam allowed by the file            test_a_partial_exam_is_accepted_only_when_the_file_allows_it
an exam segment's checks keep their detail  test_an_exam_segment_keeps_its_task_checks_under_its_prefix
two wedges in one direction are refused    test_two_wedges_in_one_direction_fail_the_separation_rule
a flat mesh gets one small enclosing ball   test_a_flat_mesh_gets_one_small_ball_that_holds_it
time-law smoothing bounds the jerk          test_the_time_law_smoothing_bounds_the_jerk_at_both_ends
a safe plan carries each sample's phase     test_a_safe_plan_carries_the_phase_of_each_sample
the retime check states its filter          test_the_retime_check_states_the_filter_it_applied
gate: stage 6 judges a file from point 0    test_the_gate_checks_the_first_point_against_the_start_state
gate: its report records the judging config test_the_gate_report_records_the_judging_config
gate: an exam's segment verdicts            test_an_exam_file_passes_only_if_every_segment_was_accepted
==========================================  ==================================================================
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_gate_rules import edited, failed, plan_doc, points  # noqa: F401  (plan_doc: a module fixture)
from test_task_checks import _contact, _wedge

from deepmp_edge.core.robot import HOME, inverse_kinematics
from deepmp_edge.planning.plan_file import plans_document
from deepmp_edge.safety import SafetyConfig, SafetyReport
from deepmp_edge.safety.gate import gate_plan_file
from deepmp_edge.safety.retime import _smooth
from deepmp_edge.safety.spheres import mesh_spheres, subdivide
from deepmp_edge.safety.task import TaskGoal, TaskRefusal, exam_checks, plan_file_checks, require, task_checks
from deepmp_edge.sim.dome import DOME_CENTRE

CFG = SafetyConfig()


# ---------------------------------------------------------------------------------------- task.py


def test_task_goal_from_dict_needs_both_task_and_goal():
    g = TaskGoal.from_dict({"task": "rtp", "goal": [0.5, 0.0, 0.05]})
    assert g.task == "rtp" and g.goal.tolist() == [0.5, 0.0, 0.05]
    for bad in ({"task": "rtp"}, {"goal": [0.5, 0.0, 0.05]}, [], None):
        with pytest.raises(ValueError, match="'task' and 'goal'"):
            TaskGoal.from_dict(bad)


#: the config field each task check is judged against
TASK_LIMITS = {"task.wpp.start_distance": "task_goal_tolerance", "task.wpp.end_distance": "task_end_tolerance",
               "task.wpp.contact_fraction": "task_contact_fraction",
               "task.wpp.length_fraction": "task_min_length_fraction", "task.wpp.lateral": "task_lateral_tolerance"}


@pytest.mark.parametrize("fault, rule, value", [
    (None, None, None),
    ("end", "task.wpp.end_distance", (0.012, 0.016)),  # the goal 12 mm back along the wedge (14 mm on the slope)
    ("short", "task.wpp.length_fraction", (0.55, 0.65)),  # the wedge stops at 60 % of its line
])
def test_wedge_checks_report_the_value_and_limit_they_judge(scene, fault, rule, value):
    q, goal = _wedge(fault)
    checks = task_checks(q, scene, goal, CFG)
    assert [c.name for c in checks] == list(TASK_LIMITS)
    for c in checks:
        assert c.limit == getattr(CFG, TASK_LIMITS[c.name]), c
        assert isinstance(c.value, float) and np.isfinite(c.value), c
        assert c.detail, c
    if rule is None:
        assert all(c.passed for c in checks)
        return
    failed = next(c for c in checks if c.name == rule)
    assert not failed.passed and value[0] < failed.value < value[1], failed
    first = next(c for c in checks if not c.passed)  # the refusal names the first failed check
    with pytest.raises(TaskRefusal, match=rf"{first.name} = {first.value:.4g} against {first.limit:.4g}"):
        require(checks, SafetyReport("wpp", CFG.to_dict()))


def test_a_wedge_that_does_not_move_has_no_contact_fraction(scene):
    start = _contact(DOME_CENTRE)
    q0 = inverse_kinematics(start, axis=np.array([0.0, 0.0, -1.0]), q0=HOME, rest_gain=0.5)
    still = np.repeat(q0[None], 30, axis=0)
    goal = TaskGoal("wpp", start + [0.04, 0.0, 0.0], start=start)
    checks = {c.name: c for c in task_checks(still, scene, goal, CFG)}
    assert checks["task.wpp.start_distance"].passed  # it is at the nipple ...
    assert checks["task.wpp.contact_fraction"].value == 0.0  # ... but palpates nothing
    assert not checks["task.wpp.contact_fraction"].passed
    q, goal = _wedge(None)
    assert {c.name: c for c in task_checks(q, scene, goal, CFG)}["task.wpp.contact_fraction"].value > 0.9


def test_contact_fraction_detail_names_the_depth_band_in_mm(scene):
    q, goal = _wedge(None)
    c = {c.name: c for c in task_checks(q, scene, goal, CFG)}["task.wpp.contact_fraction"]
    assert "0.5-8 mm deep" in c.detail  # task_indentation_min 0.0005 m, indentation_limit 0.008 m
    narrower = SafetyConfig(task_indentation_min=0.001, indentation_limit=0.006)
    c = {c.name: c for c in task_checks(q, scene, goal, narrower)}["task.wpp.contact_fraction"]
    assert "1-6 mm deep" in c.detail


def test_require_records_every_check_and_names_the_first_failure(scene):
    q, goal = _wedge("sideways")
    checks = task_checks(q, scene, goal, CFG)
    rep = SafetyReport("wpp", CFG.to_dict())
    with pytest.raises(TaskRefusal, match=r"task.wpp.lateral = "):
        require(checks, rep)
    assert [(c.name, c.value, c.limit, c.passed) for c in rep.checks] == \
        [(c.name, c.value, c.limit, c.passed) for c in checks]
    ok_q, ok_goal = _wedge(None)
    rep = SafetyReport("wpp", CFG.to_dict())
    require(task_checks(ok_q, scene, ok_goal, CFG), rep)  # accepted: no exception
    assert [c.name for c in rep.checks] == list(TASK_LIMITS) and not rep.failed()


def _exam_meta(allow_partial: bool) -> dict:
    """An exam with no wedge segment (only transfers, which carry no task goal) of 7 expected."""
    segs = [{"task": "transfer", "start_index": 0, "end_index": 9}]
    return {"task": "exam", "segments": segs, "exam": {"allow_partial": allow_partial, "expected_wedges": 7}}


def test_a_partial_exam_is_accepted_only_when_the_file_allows_it(scene):
    q = np.repeat(HOME[None], 10, axis=0)
    strict = {c.name: c for c in plan_file_checks(_exam_meta(False), q, scene, CFG)}
    assert not strict["exam.wedges"].passed and strict["exam.wedges"].value == 0.0
    assert "partial" not in strict["exam.wedges"].detail
    partial = {c.name: c for c in plan_file_checks(_exam_meta(True), q, scene, CFG)}
    assert partial["exam.wedges"].passed and "partial exam allowed" in partial["exam.wedges"].detail


def test_an_exam_segment_keeps_its_task_checks_under_its_prefix(scene):
    """An exam's wedge segment is checked like a single wedge file, each check named seg00.* with
    the same value, limit, verdict and detail; a moved goal fails there by name."""
    q, goal = _wedge(None)
    seg = {"task": "wpp", "task_goal": goal.to_dict(), "start_index": 0, "end_index": len(q) - 1}
    meta = {"task": "exam", "segments": [seg], "exam": {"expected_wedges": 1, "allow_partial": False}}
    single = plan_file_checks({"task": "wpp", "task_goal": goal.to_dict()}, q, scene, CFG)
    exam = plan_file_checks(meta, q, scene, CFG)
    assert [(c.name, c.value, c.limit, c.passed, c.detail) for c in exam[:len(single)]] == \
        [("seg00." + c.name, c.value, c.limit, c.passed, c.detail) for c in single]
    assert all(c.passed and c.detail for c in exam)
    moved = dict(seg, task_goal=TaskGoal("wpp", goal.goal + [0.0, 0.02, 0.0], start=goal.start).to_dict())
    failed = {c.name for c in plan_file_checks(dict(meta, segments=[moved]), q, scene, CFG) if not c.passed}
    assert "seg00.task.wpp.end_distance" in failed


def test_two_wedges_in_one_direction_fail_the_separation_rule():
    c0 = _contact(DOME_CENTRE)
    east = TaskGoal("wpp", c0 + [0.04, 0.0, 0.0], start=c0)
    north = TaskGoal("wpp", c0 + [0.0, 0.04, 0.0], start=c0)
    twin = TaskGoal("wpp", c0 + [0.04, 0.002, 0.0], start=c0)  # 0.05 rad from east
    ok = {c.name: c for c in exam_checks([east, north], 2, CFG)}
    assert ok["exam.separation"].passed and ok["exam.separation"].value == pytest.approx(np.pi / 2)
    bad = {c.name: c for c in exam_checks([east, twin], 2, CFG)}
    assert not bad["exam.separation"].passed and bad["exam.separation"].value == pytest.approx(0.05, abs=1e-3)
    assert bad["exam.wedges"].passed


# -------------------------------------------------------------------------------------- spheres.py


def test_a_flat_mesh_gets_one_small_ball_that_holds_it():
    """A mesh with no interior (one flat triangle, 20 mm sides) is held by one ball from the
    Badoiu-Clarkson iterations: every surface point inside, within 1 % of the smallest ball."""
    a = 0.02
    v = np.array([[0.0, 0.0, 0.0], [a, 0.0, 0.0], [a / 2, a * np.sqrt(3) / 2, 0.0]]) + [0.3, -0.1, 0.2]
    f = np.array([[0, 1, 2]])
    centres, radii = mesh_spheres(v, f)
    assert centres.shape == (1, 3) and radii.shape == (1,)
    corners, _ = subdivide(v, f, 0.002)
    assert np.linalg.norm(corners.reshape(-1, 3) - centres[0], axis=1).max() <= radii[0]
    assert a / np.sqrt(3) <= radii[0] <= 1.01 * a / np.sqrt(3)
    np.testing.assert_allclose(centres[0], v.mean(axis=0), atol=0.01 * a)


# --------------------------------------------------------------------------------------- retime.py


@pytest.mark.parametrize("window", [4, 10])
def test_the_time_law_smoothing_bounds_the_jerk_at_both_ends(window):
    """Two moving averages of ``window`` samples turn a ramp of slope a (phase per sample) into a
    law from rest to rest whose 1 kHz jerk is at most a / window^2, at the start as at the end."""
    a = 0.01
    s0 = np.linspace(0.0, 1.0, 101)  # slope 0.01 per sample
    y = _smooth(s0, window)
    assert y[0] == 0.0 and y[-1] == 1.0 and np.all(np.diff(y) >= 0)
    z = np.r_[np.zeros(3), y, np.ones(3)]  # at rest before and after
    jerk = np.abs(np.diff(z, 3))
    half = len(jerk) // 2
    assert jerk[:half].max() <= a / window**2 * (1 + 1e-9)  # the start
    assert jerk[half:].max() <= a / window**2 * (1 + 1e-9)  # the end


def _reach(scene, config=CFG):
    """make_safe of a short RTP reach from HOME towards the dome's rim (as test_gate_rules' file)."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety import make_safe
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    goal = HOME + 0.4 * (contact_pose(0.002) - HOME)
    return make_safe(promp.trajectory_to_weights(reach(goal), cfg), HOME, scene, "rtp", config, cfg)


@pytest.fixture(scope="module")
def safe_plan(scene):
    return _reach(scene)


def test_a_safe_plan_carries_the_phase_of_each_sample(safe_plan):
    s = safe_plan.s
    assert isinstance(s, np.ndarray) and s.shape == safe_plan.t.shape
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) >= 0)


def test_the_retime_check_states_the_filter_it_applied(scene, safe_plan):
    """The retime.duration detail names the two moving averages in ms; a 0.6 s window (instead of
    the default 15 ms) is stated as such and makes the plan that much longer."""
    assert "2 x 15 ms filter" in safe_plan.report.check("retime.duration").detail
    slow = _reach(scene, CFG.with_(filter_window=0.6))
    assert "2 x 600 ms filter" in slow.report.check("retime.duration").detail
    assert slow.duration >= safe_plan.duration + 1.0


# ---------------------------------------------------------------------------------------- gate.py


def test_the_gate_checks_the_first_point_against_the_start_state(plan_doc, scene, tmp_path):
    """Only the first point moved 0.1 mrad: stage 6 in the gate (which starts at point 0) sees q(0)
    off the recorded start state; the unedited file passes."""
    def nudge_first(d):
        points(d)[0]["positions"][0] += 1e-4

    res = gate_plan_file(edited(plan_doc, tmp_path, nudge_first), scene, CFG)
    assert not res.passed and "verify.start_state" in failed(res)
    assert gate_plan_file(plan_doc[0], scene, CFG).passed


def test_the_gate_report_records_the_judging_config(plan_doc, scene):
    strict = CFG.with_(indentation_limit=0.007)
    res = gate_plan_file(plan_doc[0], scene, strict)
    assert res.report.config == strict.to_dict() and res.report.to_dict()["config"]["indentation_limit"] == 0.007


class _Segment:
    """What :func:`plans_document` reads of a planner result: the safe plan and its extra keys."""

    def __init__(self, safe):
        self.safe = safe

    def extra(self) -> dict:
        return {"model": "test"}


@pytest.fixture(scope="module")
def exam_file(safe_plan, tmp_path_factory):
    """An exam plan file of one accepted RTP segment (the minimal exam: 0 wedges expected)."""
    d = plans_document([_Segment(safe_plan)], exam={"expected_wedges": 0, "allow_partial": False})
    path = tmp_path_factory.mktemp("exam") / "exam.json"
    path.write_text(json.dumps(d))
    return path, d


def test_an_exam_file_passes_only_if_every_segment_was_accepted(exam_file, scene, tmp_path):
    res = gate_plan_file(exam_file[0], scene, CFG)
    assert res.passed, res.report.reason
    assert res.report.task == "exam" and res.report.check("gate.recorded_verdict").passed

    def refuse_segment(d):
        d["metadata"]["segments"][0]["safety_report"]["passed"] = False

    res = gate_plan_file(edited(exam_file, tmp_path, refuse_segment), scene, CFG)
    assert failed(res) == {"gate.recorded_verdict"} and res.report.check("gate.recorded_verdict").value == 1.0
