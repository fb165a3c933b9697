"""Task checks (deepmp_edge.safety.task): a safe trajectory that misses its task is refused, by name.

Each test builds a joint trajectory on the synthetic dome (deepmp_edge.sim.dome) whose contact
point does exactly one thing wrong, and shows that the same construction without the fault
passes every check.

| rule                        | test                                                     |
|-----------------------------|----------------------------------------------------------|
| task.rtp.goal_distance      | test_rtp_that_stops_short_of_the_nipple_is_refused        |
| task.rtp.contact_depth      | test_rtp_that_hovers_above_the_skin_is_refused            |
| task.wpp.start_distance     | test_wedge_checks_each_fault_alone[start]                 |
| task.wpp.end_distance       | test_wedge_checks_each_fault_alone[end]                   |
| task.wpp.contact_fraction   | test_wedge_checks_each_fault_alone[lift]                  |
| task.wpp.length_fraction    | test_wedge_checks_each_fault_alone[short]                 |
| task.wpp.lateral            | test_wedge_checks_each_fault_alone[sideways]              |
| exam.wedges                 | test_exam_checks_count_and_directions                     |
| exam.separation             | test_exam_checks_count_and_directions                     |
"""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.robot import HOME, forward_kinematics, inverse_kinematics
from deepmp_edge.safety import SafetyConfig, SafetyReport, Scene
from deepmp_edge.safety.task import TaskGoal, TaskRefusal, coverage, exam_checks, plan_file_checks, require, task_checks
from deepmp_edge.sim.dome import DOME_CENTRE, DOME_HEIGHT, DOME_RADIUS, dome_height, dome_mesh

CFG = SafetyConfig()
PRESS = 0.003


@pytest.fixture(scope="module")
def scene() -> Scene:
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _normal(xy: np.ndarray) -> np.ndarray:
    g = -2 * DOME_HEIGHT * (xy - DOME_CENTRE) / DOME_RADIUS**2
    n = np.array([-g[0], -g[1], 1.0])
    return n / np.linalg.norm(n)


def _contact(xy: np.ndarray, press: float = PRESS) -> np.ndarray:
    """The point ``press`` below the dome's surface along its normal at ``xy``."""
    return np.array([xy[0], xy[1], float(dome_height(xy[None])[0])]) - press * _normal(xy)


def _chain(xys: np.ndarray, press: np.ndarray | float = PRESS) -> np.ndarray:
    """IK knots along plan-view points (K, 2), linear in between: a trajectory (10 K, 7)."""
    press = np.broadcast_to(press, (len(xys),))
    q, knots = HOME, []
    for xy, d in zip(xys, press):
        q = inverse_kinematics(_contact(xy, d), axis=-_normal(xy), q0=q, rest_gain=0.5)
        knots.append(q)
    knots = np.array(knots)
    s = np.linspace(0, len(knots) - 1, 10 * len(knots))
    return np.column_stack([np.interp(s, np.arange(len(knots)), knots[:, j]) for j in range(7)])


def _wedge(fault: str | None):
    """A 40 mm wedge from the dome's centre along +x, with one fault."""
    start_xy, end_xy = DOME_CENTRE, DOME_CENTRE + np.array([0.04, 0.0])
    u = np.linspace(0, 1, 12)
    xys = start_xy + u[:, None] * (end_xy - start_xy)
    press = np.full(len(u), PRESS)
    if fault == "sideways":
        xys = xys + np.column_stack([np.zeros_like(u), 0.02 * np.sin(np.pi * u)])
    elif fault == "short":
        xys = start_xy + (0.6 * u)[:, None] * (end_xy - start_xy)
    elif fault == "lift":
        press = np.where((u > 0.2) & (u < 0.8), -0.004, PRESS)  # 4 mm above the skin in the middle
    elif fault == "start":
        xys = xys + np.array([0.0, 0.008]) * (1 - u)[:, None]  # starts 8 mm beside the nipple
    q = _chain(xys, press)
    goal = TaskGoal("wpp", _contact(end_xy), start=_contact(start_xy))
    if fault == "end":
        goal = TaskGoal("wpp", _contact(end_xy - np.array([0.012, 0.0])), start=goal.start)  # overshoots 12 mm
    return q, goal


def test_rtp_that_stops_short_of_the_nipple_is_refused(scene):
    goal = TaskGoal("rtp", _contact(DOME_CENTRE))
    ok = _chain(np.array([DOME_CENTRE + [0.03, 0.0], DOME_CENTRE]))
    short = _chain(np.array([DOME_CENTRE + [0.03, 0.0], DOME_CENTRE + [0.012, 0.0]]))
    assert all(c.passed for c in task_checks(ok, scene, goal, CFG))
    failed = [c.name for c in task_checks(short, scene, goal, CFG) if not c.passed]
    assert failed == ["task.rtp.goal_distance"]
    rep = SafetyReport("rtp", CFG.to_dict())
    with pytest.raises(TaskRefusal, match="task.rtp.goal_distance"):
        require(task_checks(short, scene, goal, CFG), rep)
    assert not rep.passed and rep.reason.startswith("task:")


def test_rtp_that_hovers_above_the_skin_is_refused(scene):
    above = _contact(DOME_CENTRE, press=-0.0005)  # 0.5 mm above the skin: within reach of the goal, no contact
    q = _chain(np.array([DOME_CENTRE + [0.03, 0.0], DOME_CENTRE]), press=np.array([PRESS, -0.0005]))
    np.testing.assert_allclose(forward_kinematics(q[-1])[0], above, atol=1e-4)
    goal = TaskGoal("rtp", _contact(DOME_CENTRE))
    failed = [c.name for c in task_checks(q, scene, goal, CFG) if not c.passed]
    assert failed == ["task.rtp.contact_depth"]


@pytest.mark.parametrize("fault, rule", [
    ("start", "task.wpp.start_distance"),
    ("end", "task.wpp.end_distance"),
    ("lift", "task.wpp.contact_fraction"),
    ("short", "task.wpp.length_fraction"),
    ("sideways", "task.wpp.lateral"),
])
def test_wedge_checks_each_fault_alone(scene, fault, rule):
    q, goal = _wedge(None)
    assert all(c.passed for c in task_checks(q, scene, goal, CFG)), task_checks(q, scene, goal, CFG)
    q, goal = _wedge(fault)
    failed = {c.name for c in task_checks(q, scene, goal, CFG) if not c.passed}
    assert rule in failed, failed
    if fault in ("lift", "sideways", "end", "start"):
        assert failed == {rule}, failed


def test_exam_checks_count_and_directions():
    c0 = _contact(DOME_CENTRE)
    ang = np.arange(7) * 2 * np.pi / 7
    wedges = [TaskGoal("wpp", c0 + 0.04 * np.array([np.cos(a), np.sin(a), 0.0]), start=c0) for a in ang]
    assert all(c.passed for c in exam_checks(wedges, 7, CFG))
    names = {c.name for c in exam_checks(wedges[:6], 7, CFG) if not c.passed}
    assert names == {"exam.wedges"}
    assert all(c.passed for c in exam_checks(wedges[:6], 7, CFG, allow_partial=True))
    twin = wedges[:6] + [TaskGoal("wpp", wedges[0].goal + [0.0, 0.002, 0.0], start=c0)]
    assert {c.name for c in exam_checks(twin, 7, CFG) if not c.passed} == {"exam.separation"}


def test_plan_file_checks_redo_the_task_from_the_file(scene):
    q, goal = _wedge(None)
    meta = {"task": "wpp", "task_goal": goal.to_dict()}
    assert all(c.passed for c in plan_file_checks(meta, q, scene, CFG))
    moved = dict(meta, task_goal=TaskGoal("wpp", goal.goal + [0.0, 0.02, 0.0], start=goal.start).to_dict())
    assert {c.name for c in plan_file_checks(moved, q, scene, CFG) if not c.passed} >= {"task.wpp.end_distance"}
    assert plan_file_checks(meta, q, None, CFG) == []  # no scene: nothing can be checked (the gate says so)
    undeclared = [c.name for c in plan_file_checks({"task": "wpp"}, q, scene, CFG)]
    assert undeclared == ["task.declared"]


def test_coverage_grows_with_the_palpated_paths(scene):
    c0 = _contact(DOME_CENTRE)
    one = [np.array([c0 + r * np.array([1.0, 0.0, 0.0]) for r in np.linspace(0, 0.05, 30)])]
    seven = [np.array([c0 + r * np.array([np.cos(a), np.sin(a), 0.0]) for r in np.linspace(0, 0.05, 30)])
             for a in np.arange(7) * 2 * np.pi / 7]
    a, b = coverage(one, scene), coverage(seven, scene)
    assert 0.0 < a < b <= 1.0
    assert coverage([], scene) == 0.0
