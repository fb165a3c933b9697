"""End-to-end behaviour of the motion-safety stage (make_safe and verify_plan)."""

from __future__ import annotations

import helpers
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from deepmp_edge.sim.dome import DOME_CENTRE, contact_pose, dome_height, dome_mesh, reach

from deepmp_edge.core import promp
from deepmp_edge.core.joints import CONTROL_RATE_HZ
from deepmp_edge.core.robot import HOME, forward_kinematics, inverse_kinematics, load_panda
from deepmp_edge.safety import (
    CollisionRefusal,
    IndentationRefusal,
    JointLimitRefusal,
    PlanRefused,
    SafetyConfig,
    Scene,
    StartStateRefusal,
    VerificationRefusal,
    make_safe,
    verify_plan,
)

CFG = promp.ProMPConfig.for_task("rtp")
WPP = promp.ProMPConfig.for_task("wpp")
SAFETY = SafetyConfig.load()
LIM = load_panda().limits


@pytest.fixture(scope="module")
def reach_weights() -> np.ndarray:
    return helpers.reach_weights(0.002)


def assert_executable(plan, start, task, scene):
    """Every limit at 1 kHz from finite differences, the ends, and the contact rules."""
    dt = 1.0 / CONTROL_RATE_HZ
    np.testing.assert_allclose(np.diff(plan.t), dt, atol=1e-9)
    np.testing.assert_allclose(plan.q[0], start, atol=SAFETY.start_tolerance)
    assert np.all(plan.q >= LIM.lower) and np.all(plan.q <= LIM.upper)
    v = np.diff(plan.q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    assert np.all(np.abs(v) <= LIM.velocity)
    assert np.all(np.abs(a) <= LIM.acceleration)
    assert np.all(np.abs(j) <= LIM.jerk)
    assert np.abs(v[[0, -1]]).max() < 1e-3 and np.abs(a[[0, -1]]).max() < 0.5
    tip, _ = forward_kinematics(plan.q[::10])
    depth = dome_height(tip[:, :2]) - tip[:, 2]
    assert depth.max() <= SAFETY.indentation_limit + 1e-4
    if task == "wpp":
        assert (-depth).max() <= SAFETY.wpp_max_lift + 1e-4
    assert plan.report.passed and plan.report.reason is None
    assert all(c.passed for c in plan.report.checks)


def test_reach_to_contact_is_accepted_and_executable(scene, reach_weights):
    plan = make_safe(reach_weights, HOME, scene, "rtp", SAFETY, CFG)
    assert_executable(plan, HOME, "rtp", scene)
    tip, _ = forward_kinematics(plan.q[-1])
    np.testing.assert_allclose(tip[:2], DOME_CENTRE, atol=2e-3)
    assert plan.report.corrections["projection_joints"] == []
    # the contact-point speed stays under the caps (slow approach near the phantom)
    p, _ = forward_kinematics(plan.q[::5])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / (5 / CONTROL_RATE_HZ)
    assert speed.max() <= SAFETY.free_speed * 1.01
    near = (p[1:, 2] - dome_height(p[1:, :2])) < 0.5 * SAFETY.approach_distance
    assert speed[near].max() <= SAFETY.approach_speed * 1.05


def test_a_dmp_style_trajectory_input_is_fitted_first(scene):
    plan = make_safe(reach(contact_pose(0.002)), HOME, scene, "rtp", SAFETY, CFG)
    assert plan.report.corrections["input"].startswith("trajectory")
    assert_executable(plan, HOME, "rtp", scene)


def test_trajectory_through_the_table_is_refused(scene):
    target = np.array([0.35, 0.25, 0.005])  # the fingertip 5 mm above the table, away from the dome
    goal = inverse_kinematics(target, axis=np.array([0.0, 0.0, -1.0]), q0=HOME)
    with pytest.raises(CollisionRefusal) as exc:
        make_safe(reach(goal), HOME, scene, "rtp", SAFETY, CFG)
    assert "table" in str(exc.value)
    assert not exc.value.report.passed and "table" in exc.value.report.reason


def test_elbow_sweeping_through_the_phantom_is_refused(reach_weights):
    q = promp.weights_to_trajectory(reach_weights, CFG)
    elbow, _ = forward_kinematics(q[75], "panda_link4")
    v, f = dome_mesh(centre=elbow[:2], radius=0.12, height=elbow[2] + 0.03)
    with pytest.raises(CollisionRefusal) as exc:
        make_safe(reach_weights, HOME, Scene(0.0, v, f), "rtp", SAFETY, CFG)
    assert "phantom" in str(exc.value) and "panda_link" in str(exc.value)


def test_finger_pressed_too_deep_is_refused(scene):
    with pytest.raises(IndentationRefusal) as exc:
        make_safe(reach(contact_pose(SAFETY.indentation_limit + 0.003)), HOME, scene, "rtp", SAFETY, CFG)
    assert "below the phantom surface" in str(exc.value)
    assert exc.value.report.check("contact.indentation").value > SAFETY.indentation_limit


def test_slightly_past_a_joint_limit_is_corrected(scene, reach_weights):
    q = promp.weights_to_trajectory(reach_weights, CFG).copy()
    z = promp.phase(len(q))
    mid = len(q) // 2
    q[:, 6] += (LIM.upper[6] + 0.02 - q[mid, 6]) * np.sin(np.pi * z) ** 2  # 0.02 rad past the limit
    plan = make_safe(q, HOME, scene, "rtp", SAFETY, CFG)
    assert 7 in plan.report.corrections["projection_joints"]
    assert 0 < plan.report.corrections["projection_max_change"] <= SAFETY.max_projection_correction
    assert plan.q[:, 6].max() <= LIM.upper[6] - 0.5 * SAFETY.position_margin
    assert_executable(plan, HOME, "rtp", scene)


def test_far_past_a_joint_limit_is_refused(scene, reach_weights):
    q = promp.weights_to_trajectory(reach_weights, CFG).copy()
    q[:, 3] += 2.5 * np.sin(np.pi * promp.phase(len(q))) ** 2  # joint 4 far above its upper limit
    with pytest.raises(JointLimitRefusal):
        make_safe(q, HOME, scene, "rtp", SAFETY, CFG)


def test_start_away_from_the_robot_state_is_conditioned(scene, reach_weights):
    off = reach(contact_pose(0.002), start=HOME + 0.08)
    plan = make_safe(off, HOME, scene, "rtp", SAFETY, CFG)
    np.testing.assert_allclose(plan.q[0], HOME, atol=1e-9)
    assert np.max(np.abs(plan.report.corrections["start_deviation"])) == pytest.approx(0.08, abs=2e-3)
    assert_executable(plan, HOME, "rtp", scene)


def test_start_too_far_from_the_robot_state_is_refused(scene):
    with pytest.raises(StartStateRefusal) as exc:
        make_safe(reach(contact_pose(0.002), start=HOME + 0.5), HOME, scene, "rtp", SAFETY, CFG)
    assert "starts" in str(exc.value)


def test_start_state_inside_the_margin_is_refused(scene, reach_weights):
    start = HOME.copy()
    start[3] = LIM.upper[3] - 0.5 * SAFETY.position_margin
    with pytest.raises(StartStateRefusal):
        make_safe(reach_weights, start, scene, "rtp", SAFETY, CFG)


def test_wpp_path_along_the_surface_is_accepted(scene):
    start = contact_pose(0.002)
    pts = [contact_pose(0.002, dx) for dx in np.linspace(0.0, 0.04, 6)]
    q = np.concatenate([np.linspace(a, b, 30, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1][None]])
    traj = promp.weights_to_trajectory(promp.trajectory_to_weights(q, WPP), WPP)
    plan = make_safe(traj, start, scene, "wpp", SAFETY, WPP)
    assert_executable(plan, start, "wpp", scene)


def test_wpp_path_lifting_off_is_refused(scene):
    start = contact_pose(0.002)
    goal = inverse_kinematics(np.array([DOME_CENTRE[0] + 0.03, DOME_CENTRE[1], 0.1]),
                              axis=np.array([0.0, 0.0, -1.0]), q0=start)
    with pytest.raises(IndentationRefusal) as exc:
        make_safe(reach(goal, start=start), start, scene, "wpp", SAFETY, WPP)
    assert "lifts" in str(exc.value)


def test_verify_plan_refuses_a_tampered_plan(scene, reach_weights):
    plan = make_safe(reach_weights, HOME, scene, "rtp", SAFETY, CFG)
    q = plan.q.copy()
    q[len(q) // 2 :, 0] += 0.002  # a 2 mrad step: infinite jerk at 1 kHz
    with pytest.raises(VerificationRefusal) as exc:
        verify_plan((plan.t, q), scene, "rtp", SAFETY, HOME)
    assert "ratio" in str(exc.value)
    with pytest.raises(VerificationRefusal):
        verify_plan((plan.t, plan.q), scene, "rtp", SAFETY, HOME + 0.01)  # wrong start state


def _random_weights(seed: int, scale: float, base: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return base + scale * rng.standard_normal(base.shape)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.0, 0.01, 0.05, 0.2, 1.0, 30.0]))
def test_every_accepted_plan_is_executable_and_every_refusal_names_a_reason(scene, reach_weights, seed, scale):
    w = _random_weights(seed, scale, reach_weights)
    try:
        plan = make_safe(w, HOME, scene, "rtp", SAFETY, CFG)
    except PlanRefused as exc:
        assert str(exc) and "\n" not in str(exc)
        assert exc.report.reason and not exc.report.passed
        assert any(not c.passed for c in exc.report.checks)
        return
    assert_executable(plan, HOME, "rtp", scene)
