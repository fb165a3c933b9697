"""The safety stages behind one interface: each returns its checks and refusal, make_safe assembles.

The stages are run by hand on a :class:`~deepmp_edge.safety.findings.Draft` here, independently
of ``make_safe``'s loop, and their outcomes compared with the report ``make_safe`` writes.
"""

from __future__ import annotations

from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety import SafetyConfig, StartStateRefusal, make_safe
from deepmp_edge.safety.findings import Draft, StageOutcome, record
from deepmp_edge.safety.pipeline import STAGES
from deepmp_edge.safety.report import SafetyReport
from helpers import reach_weights

CFG = promp.ProMPConfig.for_task("rtp")
SAFETY = SafetyConfig.load()
LIM = load_panda().limits


@pytest.fixture(scope="module")
def weights() -> np.ndarray:
    return reach_weights()


def _draft(weights, scene, start=HOME) -> Draft:
    return Draft(weights, np.asarray(start, float), scene, "rtp", SAFETY, CFG, LIM)


def test_the_stages_outcomes_are_what_make_safe_reports(scene, weights):
    draft = _draft(weights, scene)
    checks, corrections = [], {}
    for stage in STAGES:
        out = stage.run(draft)
        assert isinstance(out, StageOutcome) and out.refusal is None
        assert out.checks and all(c.passed for c in out.checks), stage.name
        checks += out.checks
        corrections.update(out.corrections)
        if out.result is not None:
            draft = replace(draft, **{stage.name: out.result})
    plan = make_safe(weights, HOME, scene, "rtp", SAFETY, CFG)
    rep = plan.report
    assert [c.to_dict() for c in checks] == [c.to_dict() for c in rep.checks]
    assert {k: v for k, v in rep.corrections.items() if k not in ("input", "scene")} == corrections
    assert list(rep.durations) == [s.name for s in STAGES]
    np.testing.assert_array_equal(draft.retime.q, plan.q)
    np.testing.assert_array_equal(draft.projection.weights, plan.weights)
    # each check names its own stage (stages 4 and 5 are one object, 'retime')
    prefix = {"start": ("start.",), "projection": ("limits.",), "collision": ("collision.", "contact."),
              "retime": ("retime.",), "verify": ("verify.",)}
    draft = _draft(weights, scene)
    for stage in STAGES:
        out = stage.run(draft)
        assert all(c.name.startswith(prefix[stage.name]) for c in out.checks), stage.name
        if out.result is not None:
            draft = replace(draft, **{stage.name: out.result})


def test_a_refusing_stage_returns_its_refusal_and_writes_nowhere(scene, weights):
    bad = HOME.copy()
    bad[3] = LIM.upper[3] + 0.1
    draft = _draft(weights, scene, bad)
    with pytest.raises(FrozenInstanceError):
        draft.task = "wpp"
    out = STAGES[0].run(draft)  # returns, does not raise
    assert out.result is None and out.refusal[0] is StartStateRefusal and "joint 4" in out.refusal[1]
    assert [c.name for c in out.checks] == ["start.within_limits"] and not out.checks[0].passed
    assert draft.start is None  # the draft is unchanged
    report = SafetyReport("rtp", SAFETY.to_dict())
    with pytest.raises(StartStateRefusal) as exc:
        record(out, report)
    assert exc.value.report is report and report.reason == f"start: {out.refusal[1]}"
    assert [c.name for c in report.checks] == ["start.within_limits"]
    with pytest.raises(StartStateRefusal) as via_make_safe:
        make_safe(weights, bad, scene, "rtp", SAFETY, CFG)
    assert via_make_safe.value.report.to_dict()["checks"] == report.to_dict()["checks"]
