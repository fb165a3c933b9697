"""An exam's wedge retries (:func:`deepmp_edge.planning.exam._wedge`): which posture the model is
asked from, and where each attempt starts. The planning steps are replaced by recorders, so the
test pins the wiring, not the geometry (the geometry is pinned by the planner and task tests)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from deepmp_edge.core.robot import IKError
from deepmp_edge.planning import exam
from deepmp_edge.planning.config import PlanningConfig

NIPPLE_Q = np.linspace(0.1, 0.7, 7)
ALT_Q = NIPPLE_Q + np.array([0.0, 0.0, 0.0, 0.0, 3.0, 0.0, -3.0])  # a wrist-flipped start
NOW_Q = NIPPLE_Q + 0.2  # where the previous wedge ended
BACKWARD = np.linspace(ALT_Q, ALT_Q + 0.1, 24)  # the wedge's chain solved backwards to ALT_Q


class _Recorder:
    def __init__(self, fail_first: int):
        self.predicted, self.planned, self.transfers, self.fail_first = [], [], [], fail_first

    def predict(self, perception, task, pixel, start):
        self.predicted.append(np.array(start))
        return SimpleNamespace(start=np.array(start))

    def plan_prediction(self, pred, perception, start, safety_config, config, goal_skin, backward=None,
                        contact_margin=True):
        self.planned.append((pred, np.array(start)))
        self.backward, self.margins = backward, getattr(self, "margins", []) + [contact_margin]
        if len(self.planned) <= self.fail_first:
            raise IKError("the wedge cannot be followed from here", 0.0, start)
        return SimpleNamespace(task="wpp", safe=SimpleNamespace(q=np.array([start, start])))

    def plan_transfer(self, q_from, q_to, scene, safety_config, config):
        self.transfers.append((np.array(q_from), np.array(q_to)))
        return SimpleNamespace(task="transfer", safe=SimpleNamespace(q=np.array([q_from, q_to])))


@pytest.fixture
def recorder(monkeypatch):
    def make(fail_first: int) -> _Recorder:
        r = _Recorder(fail_first)
        monkeypatch.setattr(exam, "plan_prediction", r.plan_prediction)
        monkeypatch.setattr(exam, "plan_transfer", r.plan_transfer)
        monkeypatch.setattr(exam, "wedge_goal", lambda perception, path, end_height: (np.zeros(3), np.zeros(2)))
        monkeypatch.setattr(exam, "wedge_start_states", lambda pred, perception, goal, cfg: iter([(ALT_Q, BACKWARD)]))
        return r
    return make


def _planner(r: _Recorder):
    return SimpleNamespace(config=PlanningConfig(), safety_config=None, predict=r.predict)


def test_a_wedge_from_the_nipple_posture_is_predicted_from_it(recorder):
    r = recorder(fail_first=0)
    out = exam._wedge(_planner(r), SimpleNamespace(scene=None), 1, NIPPLE_Q, NOW_Q)
    assert [s.task for s in out] == ["transfer", "wpp"]
    np.testing.assert_array_equal(r.transfers[0][1], NIPPLE_Q)
    assert len(r.predicted) == 1
    np.testing.assert_array_equal(r.predicted[0], NIPPLE_Q)


def _ends() -> int:
    """How many wedge ends an exam tries from the nipple posture (the full end and its retreats)."""
    return max(1, PlanningConfig().wedge_end_retreat_steps) + 1


def test_shorter_ends_from_the_nipple_posture_come_before_any_re_posture(recorder):
    """The full wedge fails from the nipple posture: the next attempt is a shorter wedge from the
    same posture (no transfer to another posture), and so on for every end before any
    backward-solved start is tried."""
    r = recorder(fail_first=_ends() - 1)
    out = exam._wedge(_planner(r), SimpleNamespace(scene=None), 1, NIPPLE_Q, NIPPLE_Q)
    assert [s.task for s in out] == ["wpp"] and r.transfers == []
    assert len(r.planned) == _ends()
    for _, start in r.planned:
        np.testing.assert_array_equal(start, NIPPLE_Q)


def test_a_retry_from_a_backward_solved_posture_keeps_the_models_prediction_from_the_nipple(recorder):
    """Every end fails from the nipple posture; the retry transfers to the wrist-flipped posture
    and starts the wedge exactly there, but the model is asked only from the nipple posture the
    reach ended in (a start-relative model extrapolates from the flipped wrist to motions
    150-300 mm long)."""
    r = recorder(fail_first=_ends())
    out = exam._wedge(_planner(r), SimpleNamespace(scene=None), 1, NIPPLE_Q, NOW_Q)
    assert [s.task for s in out] == ["transfer", "wpp"]
    np.testing.assert_array_equal(r.transfers[-1][1], ALT_Q)
    (pred, start) = r.planned[-1]
    np.testing.assert_array_equal(start, ALT_Q)  # the wedge starts where the robot is
    assert r.backward is BACKWARD  # with the chain solved backwards to that posture at hand
    # the refused attempts from the nipple posture cost no transfer back there: one transfer, to ALT_Q
    assert len(r.transfers) == 1
    for p in r.predicted:
        np.testing.assert_array_equal(p, NIPPLE_Q)
    np.testing.assert_array_equal(pred.start, NIPPLE_Q)


def test_a_refused_re_posture_from_a_wedges_end_goes_by_the_nipple(recorder, monkeypatch):
    """The direct transfer from where the previous wedge ended to the backward-solved posture is
    refused: the robot goes back to the nipple posture and re-postures there."""
    from deepmp_edge import safety

    r = recorder(fail_first=_ends())
    inner = r.plan_transfer

    def refuse_direct(q_from, q_to, scene, safety_config, config):
        if np.array_equal(q_from, NOW_Q) and np.array_equal(q_to, ALT_Q):
            r.transfers.append((np.array(q_from), np.array(q_to)))
            raise safety.PlanRefused("the finger sweeps through the skin", SimpleNamespace())
        return inner(q_from, q_to, scene, safety_config, config)

    monkeypatch.setattr(exam, "plan_transfer", refuse_direct)
    out = exam._wedge(_planner(r), SimpleNamespace(scene=None), 1, NIPPLE_Q, NOW_Q)
    assert [s.task for s in out] == ["transfer", "transfer", "wpp"]
    np.testing.assert_array_equal(out[0].safe.q[-1], NIPPLE_Q)
    np.testing.assert_array_equal(out[1].safe.q[0], NIPPLE_Q)
    np.testing.assert_array_equal(out[1].safe.q[-1], ALT_Q)
    np.testing.assert_array_equal(r.planned[-1][1], ALT_Q)


def test_a_wedge_short_of_the_contact_margin_only_is_planned_to_the_gates_minimum_before_any_re_posture(monkeypatch):
    """Every end from the nipple posture is safe but keeps less of its length on the measured skin
    than the planner's margin (``wedge_min_contact``), the shorter ends too: the longest of them
    is planned once more held to the gate's minimum alone, from the same posture, and no
    re-posture is tried (a lost wedge, or 4-18 s of re-posture, for a wedge the gate accepts)."""
    from deepmp_edge.planning.planner import ContactMarginRefusal
    from deepmp_edge.safety.report import SafetyReport

    calls = []

    def plan_prediction(pred, perception, start, safety_config, config, goal_skin, backward=None, contact_margin=True):
        calls.append((float(goal_skin[0]), np.array(start), contact_margin))
        if contact_margin:
            raise ContactMarginRefusal("task not achieved: plan.wpp.contact_fraction = 0.93 against 0.97",
                                       SafetyReport("wpp", {}, []))
        return SimpleNamespace(task="wpp", safe=SimpleNamespace(q=np.array([start, start])))

    monkeypatch.setattr(exam, "plan_prediction", plan_prediction)
    monkeypatch.setattr(exam, "wedge_goal", lambda perception, path, end_height: (np.array([end_height, 0, 0]), np.zeros(2)))
    monkeypatch.setattr(exam, "wedge_start_states", lambda pred, perception, goal, cfg: iter([(ALT_Q, BACKWARD)]))
    planner = SimpleNamespace(config=PlanningConfig(), safety_config=None,
                              predict=lambda perception, task, pixel, start: SimpleNamespace(start=np.array(start)))
    out = exam._wedge(planner, SimpleNamespace(scene=None), 1, NIPPLE_Q, NIPPLE_Q)
    assert [s.task for s in out] == ["wpp"]
    assert [c[2] for c in calls] == [True] * _ends() + [False]
    full_end = calls[0][0]
    assert calls[-1][0] == full_end  # the longest end, not the last retreat
    assert all(np.array_equal(c[1], NIPPLE_Q) for c in calls)  # no re-posture
