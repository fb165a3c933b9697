"""Property tests of the last gate (issue 13): no unsafe plan is accepted, by an independent checker.

The checker here shares nothing with ``safety/verify.py`` or ``safety/gate.py``: finite differences
of its own, the URDF limits, and the contact point's depth below the ANALYTIC dome (the test scene
is :mod:`deepmp_edge.sim.dome`, whose paraboloid height is known in closed form), measured along
the surface normal. Hypothesis mutates a safe plan made by ``make_safe`` (bumps in one joint,
speed-ups, presses deeper, scaled written derivatives); whenever the gate accepts a mutant, the
checker must accept it too. The gate may be stricter (it checks the whole robot with coal).

- ``test_written_derivative_rules_*``: 2,000 cases of the gate's derivative and limit rules
  (pure numpy, a few seconds).
- ``test_the_gate_never_accepts_an_unsafe_mutant``: the full gate (file write, parse, coal) on
  ``DEEPMP_FUZZ_EXAMPLES`` cases (default 30, about 1 s each); run with 2000 as a benchmark.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, forward_kinematics, load_panda
from deepmp_edge.safety import SafetyConfig, Scene, make_safe, write_plan
from deepmp_edge.safety.gate import derivative_checks, gate_plan_file
from deepmp_edge.safety.plan_io import PlanArrays
from deepmp_edge.sim.dome import DOME_CENTRE, DOME_HEIGHT, DOME_RADIUS, contact_pose, dome_height, dome_mesh, reach

DT = 1e-3
CFG = SafetyConfig()


def floats(lo: float, hi: float):
    """``st.floats(lo, hi)`` without subnormals: an onnxruntime session created earlier in the same
    process (a Planner in another test) sets flush-to-zero on this thread, and hypothesis then
    refuses to draw them, so the suite's order would decide whether this test can run."""
    return st.floats(lo, hi, allow_subnormal=False)

EXAMPLES = int(os.environ.get("DEEPMP_FUZZ_EXAMPLES", "30"))


@pytest.fixture(scope="module")
def base():
    v, f = dome_mesh()
    scene = Scene(0.0, v, f)
    plan = make_safe(reach(contact_pose(0.002)), HOME, scene, "rtp", CFG, promp.ProMPConfig.for_task("rtp"))
    return scene, plan


# -- the independent checker -------------------------------------------------------------------
def dome_normal_depth(p: np.ndarray) -> np.ndarray:
    """Depth of points (P, 3) below the analytic dome (or table) along its normal, metres."""
    xy = p[:, :2]
    surf = dome_height(xy)
    r = xy - DOME_CENTRE
    inside = (r**2).sum(axis=1) < DOME_RADIUS**2
    grad = np.where(inside[:, None], -2 * DOME_HEIGHT * r / DOME_RADIUS**2, 0.0)
    cos = 1.0 / np.sqrt(1.0 + (grad**2).sum(axis=1))
    return (surf - p[:, 2]) * cos


def independent_violations(t, q, qd, qdd, cfg=CFG) -> list[str]:
    """Every safety property the checker can test on its own; empty = safe."""
    lim = load_panda().limits
    out = []
    if len(t) < 4 or np.max(np.abs(np.diff(t) - DT)) > 1e-6:
        out.append("period")
    if np.any(q < lim.lower) or np.any(q > lim.upper):
        out.append("position")
    v = np.diff(q, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    for name, x, limit in (("velocity", v, lim.velocity), ("acceleration", a, lim.acceleration), ("jerk", j, lim.jerk)):
        if np.any(np.abs(x) > limit * (1 + 1e-6)):
            out.append(name)
    if np.any(np.abs(qd) > lim.velocity) or np.any(np.abs(qdd) > lim.acceleration):
        out.append("written limits")
    if np.max(np.abs(qd[1:-1] - (q[2:] - q[:-2]) / (2 * DT))) > 0.05 * lim.velocity.max():
        out.append("written velocity inconsistent")
    tip, _ = forward_kinematics(q[:: max(1, len(q) // 400)])
    if np.max(dome_normal_depth(tip)) > cfg.indentation_limit + 1e-3:  # 1 mm: mesh chords vs paraboloid
        out.append("indentation")
    if np.min(tip[:, 2]) < -1e-3:
        out.append("below the table")
    return out


# -- 2,000 cases of the derivative rules -------------------------------------------------------
@pytest.mark.slow
@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@given(vscale=floats(0.0, 3.0), ascale=floats(0.0, 3.0), joint=st.integers(0, 6),
       bump=floats(-2.0, 2.0), start=st.integers(1, 3000), width=st.integers(1, 400))
def test_written_derivative_rules_never_accept_inconsistent_or_excessive_values(base, vscale, ascale, joint, bump,
                                                                                start, width):
    _, plan = base
    qd, qdd = plan.qd * vscale, plan.qdd * ascale
    qd[start : start + width, joint] += bump
    arr = PlanArrays(plan.t, plan.q, qd, qdd)
    checks = derivative_checks(arr, CFG.derivative_tolerance)
    accepted = all(ok for _, _, _, ok, _ in checks)
    lim = load_panda().limits
    fd_v = (plan.q[2:] - plan.q[:-2]) / (2 * DT)
    fd_a = (qd[2:] - qd[:-2]) / (2 * DT)
    consistent = (np.max(np.abs(qd[1:-1] - fd_v) / lim.velocity) <= CFG.derivative_tolerance
                  and np.max(np.abs(qdd[1:-1] - fd_a) / lim.acceleration) <= CFG.derivative_tolerance)
    within = np.all(np.abs(qd) <= lim.velocity) and np.all(np.abs(qdd) <= lim.acceleration)
    rest = max(np.abs(qd[[0, -1]]).max(), 0) <= 1e-3 and np.abs(qdd[[0, -1]]).max() <= 0.5
    assert accepted == bool(consistent and within and rest)
    if vscale in (0.0,) or abs(bump) > 0.1 or abs(vscale - 1) > 0.05:
        assert not accepted


# -- the full gate on mutated plan files -------------------------------------------------------
def _deeper(q: np.ndarray, depth: float, tail: int) -> np.ndarray:
    """Press the last ``tail`` samples ``depth`` deeper (a finite-difference Jacobian step)."""
    p0, _ = forward_kinematics(q[-1])
    jac = np.empty((3, 7))
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = 1e-6
        jac[:, i] = (forward_kinematics(q[-1] + dq)[0] - p0) / 1e-6
    step = np.linalg.pinv(jac) @ np.array([0.0, 0.0, -depth])
    ramp = np.clip((np.arange(len(q)) - (len(q) - tail)) / max(tail, 1), 0.0, 1.0)
    ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
    return q + ramp[:, None] * step[None]


@st.composite
def mutants(draw, plan):
    q, qd, qdd = plan.q.copy(), plan.qd.copy(), plan.qdd.copy()
    kind = draw(st.sampled_from(["none", "bump", "speed", "deeper", "written"]))
    n = len(q)
    if kind == "bump":
        j, amp = draw(st.integers(0, 6)), draw(floats(-0.08, 0.08))
        c, w = draw(st.integers(0, n - 1)), draw(floats(5.0, 600.0))
        q[:, j] += amp * np.exp(-(((np.arange(n) - c) / w) ** 2))
    elif kind == "speed":
        s = draw(floats(1.0, 4.0))
        k = np.arange(int((n - 1) / s) + 1) * s
        q, qd, qdd = (np.stack([np.interp(k, np.arange(n), x[:, i]) for i in range(7)], axis=1) for x in (q, qd, qdd))
    elif kind == "deeper":
        q = _deeper(q, draw(floats(0.0, 0.03)), draw(st.integers(50, 1500)))
    if kind != "written" and kind != "none" and draw(st.booleans()):  # derivatives made consistent again
        qd = np.gradient(q, DT, axis=0)
        qdd = np.gradient(qd, DT, axis=0)
        qd[[0, -1]] = 0.0
        qdd[[0, -1]] = 0.0
    if kind == "written":
        qd = qd * draw(floats(0.0, 12.0))
        qdd = qdd * draw(floats(0.0, 12.0))
    t = np.arange(len(q)) * DT
    return kind, t, q, qd, qdd


@pytest.mark.slow
def test_the_gate_never_accepts_an_unsafe_mutant(base, tmp_path):
    scene, plan = base
    seen = {"accepted": 0, "refused": 0}
    by_kind: dict = {}

    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
    @given(m=mutants(plan))
    def run(m):
        kind, t, q, qd, qdd = m
        mutant = type("P", (), {"t": t, "q": q, "qd": qd, "qdd": qdd, "report": plan.report})()
        path = tmp_path / "mutant.json"
        write_plan(path, mutant, {})
        res = gate_plan_file(path, scene, CFG)
        bad = independent_violations(t, q, qd, qdd)
        seen["accepted" if res.passed else "refused"] += 1
        k = by_kind.setdefault(kind, [0, 0, 0])  # accepted, refused, unsafe by the checker
        k[0 if res.passed else 1] += 1
        k[2] += bool(bad)
        assert not (res.passed and bad), f"gate accepted an unsafe {kind} mutant: {bad}"

    run()
    print(f"\ngate fuzz: {sum(seen.values())} cases, {seen}; per kind [accepted, refused, unsafe]: {by_kind}")
    assert seen["refused"] > 0 and seen["accepted"] > 0, seen  # both verdicts exercised
