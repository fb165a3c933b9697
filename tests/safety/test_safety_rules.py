"""Every rule that can refuse a plan in the motion-safety stage, pinned by a single-fault test.

Each test builds an input that breaks ONE rule (a trajectory, a scene, a config value or a
tampered 1 kHz plan), asserts the refusal's class (= stage) and that the report's failed checks
are exactly the ones that name that rule, and shows the same input with the violation removed
(a smaller offset, a hover instead of a touch, the default config) accepted. Inputs are built
from the synthetic dome scene (:mod:`deepmp_edge.sim.dome`); stage-6 inputs are 1 kHz plans
timed here by a quintic time law (zero velocity and acceleration at both ends), so they do not
depend on stages 1-5. Shared plans are built once per module.

Issue 16's two surviving mutations are killed here: the verification jerk check made unable to
fail (``test_verify_jerk_ratio``: a jerk-only fault) and the "vertex of a non-finger link below
the phantom surface" test made unable to fire (``test_link_inside_the_phantom``: links under the
phantom's top surface but farther than their clearance from every phantom triangle, which no
mesh distance query sees).

======================================  ==========================  ========================================  ==========================================
rule                                    refusal (stage)             failed check(s)                           test
======================================  ==========================  ========================================  ==========================================
start state inside limits - margin      StartStateRefusal (start)   start.within_limits                       test_start_state_outside_the_margin
start deviation <= max_start_deviation  StartStateRefusal (start)   start.deviation                           test_start_deviation
excursion <= max_projection_correction  JointLimitRefusal           limits.correction (before the QP)         test_limit_excursion_beyond_the_bound
QP correction <= the same bound         JointLimitRefusal           limits.correction (after the QP)          test_projection_correction_beyond_the_bound
certified distance >= margin / 2        JointLimitRefusal           limits.min_distance                       test_uncertified_projection
projection QP solvable                  JointLimitRefusal           limits.qp                                 test_projection_qp_failure
table clearance, arm links              CollisionRefusal            collision.table.panda_link1               test_table_clearance_arm
table clearance, tool / tactile         CollisionRefusal            collision.table.tactile_patch             test_table_clearance_tool
non-finger link inside the phantom      CollisionRefusal            collision.phantom.panda_link0..4 (= 0)    test_link_inside_the_phantom
phantom clearance, arm / tool           CollisionRefusal            collision.phantom.panda_link7 / _rightf.  test_phantom_clearance[arm|tool]
finger indentation along the normal     IndentationRefusal          contact.indentation                       test_indentation (rtp), test_wpp_indentation
RTP contact window (no early touch)     IndentationRefusal          contact.rtp_early_touch                   test_rtp_early_touch
WPP lift-off                            IndentationRefusal          contact.wpp_lift                          test_wpp_lift
transfer contact windows                IndentationRefusal          contact.rtp_early_touch                   test_transfer_windows, test_transfer_mid_touch
self-collision                          CollisionRefusal            collision.self                            test_self_collision
plan duration <= max_duration           RetimingRefusal             retime.feasible ("max_duration")          test_retime_duration
1 kHz jerk after retiming               RetimingRefusal             retime.feasible ("jerk limit")            test_retime_jerk
1 kHz acceleration after retiming       RetimingRefusal             retime.feasible ("acceleration limit")    test_retime_acceleration
contact-speed caps (1 kHz re-measure)   RetimingRefusal             retime.feasible ("contact_speed limit")   test_retime_contact_speed
verify: 1 ms sample period              VerificationRefusal         verify.sample_period                      test_verify_sample_period
verify: q(0) = start state              VerificationRefusal         verify.start_state                        test_verify_start_state
verify: position limits                 VerificationRefusal         verify.position                           test_verify_position
verify: velocity ratio                  VerificationRefusal         verify.velocity_ratio                     test_verify_velocity_ratio
verify: acceleration ratio              VerificationRefusal         verify.acceleration_ratio                 test_verify_acceleration_ratio
verify: jerk ratio                      VerificationRefusal         verify.jerk_ratio                         test_verify_jerk_ratio
verify: rest at both ends (velocity)    VerificationRefusal         verify.end_velocity                       test_verify_end_velocity[first|last]
verify: rest at both ends (accel.)      VerificationRefusal         verify.end_acceleration                   test_verify_end_acceleration[first|last]
verify: table clearance (coal)          VerificationRefusal         verify.collision.table                    test_verify_table, _penetration
verify: phantom clearance (coal)        VerificationRefusal         verify.collision.phantom                  test_verify_phantom, _penetration
verify: self-collision (coal)           VerificationRefusal         verify.collision.self                     test_verify_self_collision, _refused
verify: lifted finger (indentation)     VerificationRefusal         verify.collision.indentation              test_verify_transient_indentation
verify: contact depth (ray cast)        VerificationRefusal         verify.contact.depth (+ indentation)      test_verify_contact_depth
verify: RTP / transfer contact window   VerificationRefusal         verify.collision.early_touch              test_verify_early_touch, test_verify_transfer_windows
verify: WPP lift                        VerificationRefusal         verify.contact.lift                       test_verify_wpp_lift
======================================  ==========================  ========================================  ==========================================

Stage 6's coal pairs once sat 44 indices off (the copied SRDF pairs came first), so its table /
phantom clearance margins were not held and hits were named after the wrong kind; these tests
found it, and ``test_verify_table`` / ``_phantom`` / ``_self_collision`` pin the fix.

Not reached by a single-fault input (stated, not hidden): stage 4's velocity re-measurement
(full velocity scale with every other limit out of the way still leaves 0.7 of the limit) and
"TOPP-RA returned None"; the independent stage-6 velocity check is pinned above. The slow
approach itself (the cap near the skin) is asserted in ``tests/safety/test_safety_pipeline.py``. The verify-plan gate's own rules
(file bounds, recorded config, written derivatives) are in ``tests/safety/test_gate_rules.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.joints import CONTROL_RATE_HZ
from deepmp_edge.core.robot import HOME, inverse_kinematics, load_panda
from deepmp_edge.safety import (
    CollisionRefusal,
    IndentationRefusal,
    JointLimitRefusal,
    PlanRefused,
    RetimingRefusal,
    SafetyConfig,
    SafetyReport,
    Scene,
    StartStateRefusal,
    VerificationRefusal,
    make_safe,
    verify_plan,
)
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach
from deepmp_edge.safety.projection import project_weights as _TRUE_PROJECTION  # before any fault injection

RTP = promp.ProMPConfig.for_task("rtp")
WPP = promp.ProMPConfig.for_task("wpp")
SAFETY = SafetyConfig()
LIM = load_panda().limits
DT = 1.0 / CONTROL_RATE_HZ


# ----------------------------------------------------------------------------- builders


def W(*poses: np.ndarray) -> np.ndarray:
    """ProMP weights (7 * N,) from N joint poses (one per basis function, in phase order).

    The basis is normalised and smooth, so the curve passes near each pose in turn."""
    return np.stack(poses, axis=1).ravel()


def wpp_path(points: list) -> np.ndarray:
    """A WPP joint trajectory through contact poses (piecewise linear, ridge-fitted), (150, 7)."""
    q = np.concatenate([np.linspace(a, b, 30, endpoint=False) for a, b in zip(points[:-1], points[1:])]
                       + [points[-1][None]])
    return promp.weights_to_trajectory(promp.trajectory_to_weights(q, WPP), WPP)


def wpp_points(dx_mid: float = 0.024, press_mid: float = 0.002) -> list:
    """Six contact poses along +x from the dome centre; the fourth replaced by ``press_mid``."""
    pts = [contact_pose(0.002, dx) for dx in np.linspace(0.0, 0.04, 6)]
    pts[3] = contact_pose(press_mid, dx_mid)
    return pts


def timed(weights: np.ndarray, cfg: promp.ProMPConfig, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """1 kHz plan (t (K,), q (K, 7)) along the ProMP curve with a quintic time law (rest at both ends)."""
    t = np.arange(int(round(duration * CONTROL_RATE_HZ)) + 1) * DT
    tau = t / t[-1]
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return t, promp.weights_to_trajectory(weights, cfg, z=s)


def double_integral(acc: np.ndarray, n: int, at: int) -> np.ndarray:
    """Position offset (n,) whose second finite difference / dt^2 is ``acc`` from sample ``at``."""
    a = np.zeros(n - 2)
    a[at : at + len(acc)] = acc
    v = np.concatenate([[0.0], np.cumsum(a) * DT])  # (n - 1,)
    return np.concatenate([[0.0], np.cumsum(v) * DT])  # (n,)


def sin2_pulses(peak: float, samples: int, signs=(1, -1, -1, 1)) -> np.ndarray:
    """Acceleration pulses peak * sin^2 (smooth: jerk <= pi peak / (samples dt)); +,-,-,+ returns
    velocity and position to zero."""
    one = peak * np.sin(np.pi * np.arange(samples) / samples) ** 2
    return np.concatenate([s * one for s in signs])


def failed(report: SafetyReport) -> set:
    return {c.name for c in report.failed()}


def refusal(exc_type: type, fn, *args, **kwargs) -> PlanRefused:
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    exc = info.value
    assert type(exc) is exc_type  # the stage that refused, not a neighbour's subclass
    assert not exc.report.passed and exc.report.reason.startswith(exc.stage + ":")
    return exc


def accepted(plan) -> None:
    assert plan.report.passed and not plan.report.failed()


def verify_refusal(plan: tuple, scene: Scene, task: str, start: np.ndarray, config: SafetyConfig = SAFETY) -> set:
    exc = refusal(VerificationRefusal, verify_plan, plan, scene, task, config, start)
    return failed(exc.report)


def verify_ok(plan: tuple, scene: Scene, task: str, start: np.ndarray, config: SafetyConfig = SAFETY) -> None:
    rep = verify_plan(plan, scene, task, config, start)
    assert rep.passed and not rep.failed()


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def reach_w() -> np.ndarray:
    return promp.trajectory_to_weights(reach(contact_pose(0.002)), RTP)


@pytest.fixture(scope="module")
def base_plan(scene, reach_w):
    """The accepted reach-to-contact plan that the stage-6 tampering tests start from."""
    plan = make_safe(reach_w, HOME, scene, "rtp", SAFETY, RTP)
    accepted(plan)
    return plan


def test_the_unmodified_inputs_are_accepted(base_plan):
    """The 'violation removed' side of the config faults below: the default config passes."""
    accepted(base_plan)
    assert base_plan.report.config == SAFETY.to_dict()
    assert all(c.detail for c in base_plan.report.checks)  # each check says what it measured, in which unit


# ----------------------------------------------------------------------------- stage 1


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_start_state_outside_the_margin(scene, side):
    j = 6
    inside, outside = HOME.copy(), HOME.copy()
    if side == "lower":
        inside[j], outside[j] = LIM.lower[j] + 2 * SAFETY.position_margin, LIM.lower[j] + 0.5 * SAFETY.position_margin
    else:
        inside[j], outside[j] = LIM.upper[j] - 2 * SAFETY.position_margin, LIM.upper[j] - 0.5 * SAFETY.position_margin
    traj = reach(contact_pose(0.002), start=inside)
    exc = refusal(StartStateRefusal, make_safe, traj, outside, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"start.within_limits"} and "joint 7" in str(exc)
    accepted(make_safe(traj, inside, scene, "rtp", SAFETY, RTP))


def test_start_state_margin_boundary():
    """The band is closed: a start exactly at limit + margin may start a plan, one ulp beyond not."""
    from deepmp_edge.safety.start import check_start_state

    lo, hi = LIM.lower + SAFETY.position_margin, LIM.upper - SAFETY.position_margin
    for j in (0, 6):
        for edge, out in ((lo, -np.inf), (hi, np.inf)):
            s = HOME.copy()
            s[j] = edge[j]
            assert check_start_state(s, LIM.lower, LIM.upper, SAFETY.position_margin) is None
            s[j] = np.nextafter(edge[j], out)
            assert f"joint {j + 1}" in check_start_state(s, LIM.lower, LIM.upper, SAFETY.position_margin)


def test_start_deviation(scene):
    def offset(d):
        s = HOME.copy()
        s[6] += d
        return reach(contact_pose(0.002), start=s)

    exc = refusal(StartStateRefusal, make_safe, offset(SAFETY.max_start_deviation + 0.05), HOME, scene, "rtp",
                  SAFETY, RTP)
    assert failed(exc.report) == {"start.deviation"}
    assert exc.report.check("start.deviation").value == pytest.approx(SAFETY.max_start_deviation + 0.05, abs=2e-3)
    accepted(make_safe(offset(SAFETY.max_start_deviation - 0.05), HOME, scene, "rtp", SAFETY, RTP))


# ----------------------------------------------------------------------------- stage 2


def _bump_past_limit(reach_w: np.ndarray, excess: float) -> np.ndarray:
    """The reach with joint 7 pushed ``excess`` rad past its upper limit at mid-path."""
    q = promp.weights_to_trajectory(reach_w, RTP).copy()
    q[:, 6] += (LIM.upper[6] + excess - q[75, 6]) * np.sin(np.pi * promp.phase(len(q))) ** 2
    return q


def test_limit_excursion_beyond_the_bound(scene, reach_w):
    bound = SAFETY.max_projection_correction
    far = _bump_past_limit(reach_w, bound + 0.05 - SAFETY.position_margin)  # leaves the band by bound + 0.05
    exc = refusal(JointLimitRefusal, make_safe, far, HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"limits.correction"}
    assert exc.report.check("limits.correction").value == pytest.approx(bound + 0.05, abs=0.01)
    near = make_safe(_bump_past_limit(reach_w, bound - 0.05 - SAFETY.position_margin), HOME, scene, "rtp", SAFETY, RTP)
    accepted(near)
    assert near.report.corrections["projection_joints"] == [7]


def _patched_projection(monkeypatch, **changes):
    """Stage 2's projection returning its true result with some fields changed (fault injection)."""
    from deepmp_edge.safety import projection

    def patched(*args, **kwargs):
        res = _TRUE_PROJECTION(*args, **kwargs)
        return dataclasses.replace(res, **{k: f(res) for k, f in changes.items()})

    monkeypatch.setattr(projection, "project_weights", patched)  # the name stage 2 calls


def test_projection_correction_beyond_the_bound(scene, reach_w, monkeypatch):
    """A QP correction above the bound is refused even when the excursion itself was within it."""
    traj = _bump_past_limit(reach_w, 0.02)
    accepted(make_safe(traj, HOME, scene, "rtp", SAFETY, RTP))
    _patched_projection(monkeypatch, max_correction=lambda r: SAFETY.max_projection_correction + 0.01)
    exc = refusal(JointLimitRefusal, make_safe, traj, HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"limits.correction"} and "exceeds" in str(exc)


def test_uncertified_projection(scene, reach_w, monkeypatch):
    """A projection whose certified distance to a limit is below half the margin is refused."""
    _patched_projection(monkeypatch, min_distance=lambda r: np.minimum(r.min_distance, 0.4 * SAFETY.position_margin))
    exc = refusal(JointLimitRefusal, make_safe, reach_w, HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"limits.min_distance"} and "certified" in str(exc)
    _patched_projection(monkeypatch, min_distance=lambda r: np.minimum(r.min_distance, 0.6 * SAFETY.position_margin))
    accepted(make_safe(reach_w, HOME, scene, "rtp", SAFETY, RTP))


def test_projection_qp_failure(scene, reach_w):
    """A margin so small that no constraint grid can certify it: the projection fails."""
    exc = refusal(JointLimitRefusal, make_safe, reach_w, HOME, scene, "rtp", SAFETY.with_(position_margin=1e-6), RTP)
    assert failed(exc.report) == {"limits.qp"} and "projection failed" in str(exc)
    accepted(make_safe(reach_w, HOME, scene, "rtp", SAFETY.with_(position_margin=1e-4), RTP))


# ----------------------------------------------------------------------------- stage 3


def test_table_clearance_arm(scene, reach_w, base_plan):
    """panda_link1 (static, 0.141 m up) against an arm clearance it breaks; the tool keeps its own."""
    low = base_plan.report.check("collision.table.panda_link1").value
    others = min(c.value for c in base_plan.report.checks
                 if c.name.startswith("collision.table.") and c.name != "collision.table.panda_link1"
                 and c.limit == SAFETY.clearance_table)
    assert low + 0.01 < others  # link1 is the lowest arm link, by a centimetre
    exc = refusal(CollisionRefusal, make_safe, reach_w, HOME, scene, "rtp", SAFETY.with_(clearance_table=low + 0.005), RTP)
    assert failed(exc.report) == {"collision.table.panda_link1"} and "above the table" in str(exc)
    accepted(make_safe(reach_w, HOME, scene, "rtp", SAFETY.with_(clearance_table=low - 0.01), RTP))


def test_table_clearance_tool(scene):
    """The fingertip brought 5 mm above the table away from the phantom (tool clearance 10 mm)."""

    def to_height(h):
        return reach(inverse_kinematics(np.array([0.35, 0.25, h]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME))

    exc = refusal(CollisionRefusal, make_safe, to_height(0.005), HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"collision.table.tactile_patch"}
    assert exc.report.check("collision.table.tactile_patch").limit == SAFETY.clearance_table_tool
    accepted(make_safe(to_height(0.03), HOME, scene, "rtp", SAFETY, RTP))


def _roof(scene: Scene, reach_w: np.ndarray, gap: float) -> Scene:
    """The dome plus a horizontal square 'roof' over the robot's base, ``gap`` above the highest
    robot point under it along the reach: what a camera sees as the top of a phantom the
    shoulder stands in, with no triangle near any link (as where a depth mesh drops its walls)."""
    from deepmp_edge.safety.collision import joint_poses, posed_vertices
    from deepmp_edge.safety.robot_geometry import robot_geometry

    half = 0.05
    q = promp.weights_to_trajectory(reach_w, RTP, z=np.linspace(0, 1, 400))
    verts = posed_vertices(robot_geometry(), joint_poses(q))
    under = np.all(np.abs(verts[..., :2]) < half + 0.03, axis=-1)
    h = float(verts[..., 2][under].max()) + gap
    sq = np.array([[-half, -half, h], [half, -half, h], [half, half, h], [-half, half, h]])
    v = np.vstack([scene.phantom_vertices, sq])
    f = np.vstack([scene.phantom_faces, len(scene.phantom_vertices) + np.array([[0, 1, 2], [0, 2, 3]])])
    return Scene(0.0, v, f)


def test_link_inside_the_phantom(scene, reach_w):
    """Links beneath the phantom's top surface are inside it even with no triangle within their
    clearance (5 cm here): only the below-the-surface test can refuse this."""
    roofed = _roof(scene, reach_w, gap=0.05)
    exc = refusal(CollisionRefusal, make_safe, reach_w, HOME, roofed, "rtp", SAFETY, RTP)
    bad = failed(exc.report)
    assert bad and all(n.startswith("collision.phantom.panda_link") for n in bad)
    assert {f"collision.phantom.panda_link{i}" for i in (1, 2, 3, 4)} <= bad  # the links under the roof
    assert all(exc.report.check(n).value <= 0.0 for n in bad)  # inside: distance 0
    assert "phantom" in str(exc)
    # the same roof moved aside, beside the dome (nothing beneath it), is accepted
    v = roofed.phantom_vertices.copy()
    v[len(scene.phantom_vertices):, :2] += np.array([0.5, 0.6])
    accepted(make_safe(reach_w, HOME, Scene(0.0, v, roofed.phantom_faces), "rtp", SAFETY, RTP))


def _stage3_failures(reach_w: np.ndarray, scene: Scene, config: SafetyConfig) -> set:
    from deepmp_edge.safety.collision import check_collisions

    try:
        check_collisions(reach_w, RTP, scene, "rtp", config, SafetyReport("rtp", config.to_dict()))
    except PlanRefused as exc:
        return failed(exc.report)
    return set()


def _onset(reach_w: np.ndarray, scene: Scene, field: str, lo: float, hi: float) -> float:
    """Smallest clearance (to 1 mm) at which stage 3 refuses the reach, by bisection: the distance
    of the closest link of that group (the report's far values are only lower bounds)."""
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _stage3_failures(reach_w, scene, SAFETY.with_(**{field: mid})) else (mid, hi)
    return hi


@pytest.mark.parametrize("group", ["arm", "tool"])
def test_phantom_clearance(scene, reach_w, group):
    """The closest arm link (panda_link7, ~12 cm) / tool link (right finger, ~11 mm) against a
    clearance it alone breaks."""
    name, field, lo, hi = {"arm": ("collision.phantom.panda_link7", "clearance_phantom", 0.05, 0.2),
                           "tool": ("collision.phantom.panda_rightfinger", "clearance_phantom_tool", 0.004, 0.05)}[group]
    d = _onset(reach_w, scene, field, lo, hi)
    assert _stage3_failures(reach_w, scene, SAFETY.with_(**{field: d + 0.005})) == {name}  # alone, by 5 mm
    exc = refusal(CollisionRefusal, make_safe, reach_w, HOME, scene, "rtp", SAFETY.with_(**{field: d + 0.003}), RTP)
    assert failed(exc.report) == {name} and "of the phantom" in str(exc)
    assert exc.report.check(name).value < d + 0.003
    accepted(make_safe(reach_w, HOME, scene, "rtp", SAFETY.with_(**{field: d - 0.003}), RTP))


def test_indentation(scene):
    exc = refusal(IndentationRefusal, make_safe, reach(contact_pose(SAFETY.indentation_limit + 0.0005)), HOME,
                  scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"contact.indentation"} and "below the phantom surface" in str(exc)
    assert SAFETY.indentation_limit < exc.report.check("contact.indentation").value < SAFETY.indentation_limit + 0.002
    accepted(make_safe(reach(contact_pose(SAFETY.indentation_limit - 0.002)), HOME, scene, "rtp", SAFETY, RTP))


def test_wpp_indentation(scene):
    start = contact_pose(0.002)
    exc = refusal(IndentationRefusal, make_safe, wpp_path(wpp_points(press_mid=0.0095)), start, scene, "wpp",
                  SAFETY, WPP)
    assert failed(exc.report) == {"contact.indentation"}
    accepted(make_safe(wpp_path(wpp_points(press_mid=0.006)), start, scene, "wpp", SAFETY, WPP))


def _early(touch: bool) -> np.ndarray:
    """HOME, then down to a point 2 cm from the dome centre (touching it, or hovering 3 cm above),
    up again, and the final approach to the centre: the touch lies at ~40 % of the path."""
    b = contact_pose(0.012 if touch else -0.03, -0.02)
    return W(HOME, HOME, contact_pose(-0.03, -0.02), b, contact_pose(-0.03, -0.02), contact_pose(-0.03),
             contact_pose(0.002), contact_pose(0.002))


def test_rtp_early_touch(scene):
    exc = refusal(IndentationRefusal, make_safe, _early(True), HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"contact.rtp_early_touch"} and "outside the contact window" in str(exc)
    assert 0 < exc.report.check("contact.rtp_early_touch").value < SAFETY.indentation_limit  # a touch, not a press
    accepted(make_safe(_early(False), HOME, scene, "rtp", SAFETY, RTP))


def test_wpp_lift(scene):
    start = contact_pose(0.002)
    exc = refusal(IndentationRefusal, make_safe, wpp_path(wpp_points(press_mid=-0.025)), start, scene, "wpp",
                  SAFETY, WPP)
    assert failed(exc.report) == {"contact.wpp_lift"} and "lifts" in str(exc)
    assert exc.report.check("contact.wpp_lift").value > SAFETY.wpp_max_lift
    accepted(make_safe(wpp_path(wpp_points(press_mid=-0.01)), start, scene, "wpp", SAFETY, WPP))


def _transfer(dip: float) -> tuple[np.ndarray, np.ndarray]:
    """From contact 4 cm off the centre, up and over to hover 3 cm above a point 2 cm on the other
    side (``dip`` 0), or dip towards the skin there (``dip`` 1: the 2 mm contact pose's weights,
    1.4: a light touch), and down to the centre. Returns (weights, start state)."""
    a, c, bh = contact_pose(0.002, 0.04), contact_pose(0.002), contact_pose(-0.03, -0.02)
    mid = bh + dip * (contact_pose(0.002, -0.02) - bh)
    return W(a, contact_pose(-0.03, 0.04), bh, mid, bh, contact_pose(-0.03), c, c), a


def test_transfer_windows(scene):
    """A transfer may touch in its first and final windows; the same path as an RTP may not."""
    w, a = _transfer(0.0)
    plan = make_safe(w, a, scene, "transfer", SAFETY, RTP)
    accepted(plan)
    assert plan.report.check("contact.indentation").value > 0  # it does touch (at both ends)
    exc = refusal(IndentationRefusal, make_safe, w, a, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"contact.rtp_early_touch"}


def test_transfer_mid_touch(scene):
    w, a = _transfer(1.4)
    exc = refusal(IndentationRefusal, make_safe, w, a, scene, "transfer", SAFETY, RTP)
    assert failed(exc.report) == {"contact.rtp_early_touch"}
    assert 0 < exc.report.check("contact.rtp_early_touch").value < SAFETY.indentation_limit
    w, a = _transfer(0.8)
    accepted(make_safe(w, a, scene, "transfer", SAFETY, RTP))


#: A folded wrist (joint 4 near -3 rad, joint 6 at 1.04 rad) that puts the tactile patch into panda_link1.
SELF_HIT = np.array([-0.033, -0.431, -0.125, -2.975, -0.052, 1.042, 0.644])


def test_self_collision(scene):
    def fold(lam):
        return promp.trajectory_to_weights(reach(HOME + lam * (SELF_HIT - HOME)), RTP)

    exc = refusal(CollisionRefusal, make_safe, fold(1.0), HOME, scene, "rtp", SAFETY, RTP)
    assert failed(exc.report) == {"collision.self"} and "self-collision" in str(exc)
    accepted(make_safe(fold(0.8), HOME, scene, "rtp", SAFETY, RTP))


# ----------------------------------------------------------------------------- stages 4-5


def test_retime_duration(scene, reach_w, base_plan):
    limit = base_plan.duration - 0.5
    exc = refusal(RetimingRefusal, make_safe, reach_w, HOME, scene, "rtp", SAFETY.with_(max_duration=limit), RTP)
    assert failed(exc.report) == {"retime.feasible"} and "max_duration" in str(exc)
    accepted(make_safe(reach_w, HOME, scene, "rtp", SAFETY.with_(max_duration=base_plan.duration + 0.5), RTP))


def test_retime_contact_speed(scene, reach_w):
    """TOPP-RA given the full contact-speed cap (factor 1) and one attempt: the jerk filter then
    overshoots the cap and the 1 kHz re-measurement refuses; a second attempt (the contact-speed factor lowered)
    recovers, as the default three do with the default factor."""
    one = SAFETY.with_(speed_cap_factor=1.0, retime_attempts=1)
    exc = refusal(RetimingRefusal, make_safe, reach_w, HOME, scene, "rtp", one, RTP)
    assert failed(exc.report) == {"retime.feasible"} and "contact_speed limit" in str(exc)
    plan = make_safe(reach_w, HOME, scene, "rtp", one.with_(retime_attempts=2), RTP)
    accepted(plan)
    assert "attempt 2" in plan.report.check("retime.duration").detail


def test_retime_acceleration(scene, reach_w):
    """Full velocity and acceleration scales, contact-speed caps out of the way, one attempt: the
    filtered time law overshoots the acceleration limit (5 %); with a second attempt it passes."""
    one = SAFETY.with_(velocity_scale=1.0, acceleration_scale=1.0, speed_cap_factor=1.0, free_speed=5.0,
                       approach_speed=5.0, retime_attempts=1)
    exc = refusal(RetimingRefusal, make_safe, reach_w, HOME, scene, "rtp", one, RTP)
    assert failed(exc.report) == {"retime.feasible"} and "acceleration limit" in str(exc)
    accepted(make_safe(reach_w, HOME, scene, "rtp", one.with_(retime_attempts=2), RTP))


def test_retime_jerk(scene, reach_w):
    """Stage 4 re-measures the 1 kHz jerk (TOPP-RA does not bound it): against a jerk limit 40x
    tighter than Franka's, with velocity and acceleration limits unchanged, it refuses."""
    from deepmp_edge.safety.collision import check_collisions
    from deepmp_edge.safety.retime import retime

    cfg = SAFETY.with_(retime_attempts=1)
    col = check_collisions(reach_w, RTP, scene, "rtp", cfg, SafetyReport("rtp", cfg.to_dict()))
    tight = dataclasses.replace(LIM, jerk=LIM.jerk / 40)
    rep = SafetyReport("rtp", cfg.to_dict())
    with pytest.raises(RetimingRefusal) as info:
        retime(reach_w, RTP, col.phases, col.contact_gap, cfg, rep, tight)
    assert failed(rep) == {"retime.feasible"} and "jerk limit" in str(info.value)
    rep = SafetyReport("rtp", cfg.to_dict())
    retime(reach_w, RTP, col.phases, col.contact_gap, cfg, rep, LIM)
    assert not failed(rep) and rep.check("retime.jerk_ratio").value <= 1.0


# ----------------------------------------------------------------------------- stage 6


def _tampered(plan, joint: int, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = plan.q.copy()
    q[:, joint] += offset
    return plan.t, q


def test_verify_rejects_a_malformed_start_state(scene, base_plan):
    """A start state that is not 7 joints is an input error, never broadcast against q(0)."""
    for bad in (HOME[:1], HOME[:6], HOME[None]):
        with pytest.raises(ValueError, match="start_state"):
            verify_plan((base_plan.t, base_plan.q), scene, "rtp", SAFETY, bad)


def test_verify_lists_only_the_rules_it_checked(scene, base_plan):
    """Without a phantom no phantom or contact rule is listed as checked; WPP has no contact window."""
    plan = (base_plan.t, base_plan.q)
    table_only = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    names = {c.name for c in verify_plan(plan, table_only, "rtp", SAFETY, HOME).checks}
    assert "verify.collision.table" in names
    assert not names & {"verify.collision.indentation", "verify.collision.early_touch", "verify.contact.depth"}
    t, q = timed(promp.trajectory_to_weights(wpp_path(wpp_points()), WPP), WPP, 8.0)
    names = {c.name for c in verify_plan((t, q), scene, "wpp", SAFETY, q[0]).checks}
    assert "verify.contact.lift" in names and "verify.collision.early_touch" not in names


def test_verify_sample_period(scene, base_plan):
    t = base_plan.t.copy()
    t[len(t) // 2 :] += 0.5e-3  # one 1.5 ms step
    assert verify_refusal((t, base_plan.q), scene, "rtp", HOME) == {"verify.sample_period"}
    t[len(t) // 2 :] -= 0.5e-3 - 0.5e-6  # within the 1 us tolerance
    verify_ok((t, base_plan.q), scene, "rtp", HOME)


def test_verify_start_state(scene, base_plan):
    start = HOME.copy()
    start[2] += 10 * SAFETY.start_tolerance
    assert verify_refusal((base_plan.t, base_plan.q), scene, "rtp", start) == {"verify.start_state"}
    start[2] = HOME[2] + 0.5 * SAFETY.start_tolerance
    verify_ok((base_plan.t, base_plan.q), scene, "rtp", start)


def test_verify_position(scene, reach_w):
    """The plan corrected 1 cm inside joint 7's upper limit, pushed 5 mm past it slowly."""
    plan = make_safe(_bump_past_limit(reach_w, 0.02), HOME, scene, "rtp", SAFETY, RTP)
    n = len(plan.t)
    gap = LIM.upper[6] - plan.q[:, 6].max()
    bump = np.sin(np.pi * np.arange(n) / (n - 1)) ** 2
    exc = refusal(VerificationRefusal, verify_plan, _tampered(plan, 6, (gap + 0.005) * bump), scene, "rtp", SAFETY, HOME)
    assert failed(exc.report) == {"verify.position"}
    c = exc.report.check("verify.position")
    assert c.limit == 0.0 and -0.005 - 1e-9 <= c.value < 0  # the URDF limit itself, up to 5 mrad past it
    verify_ok(_tampered(plan, 6, (gap - 0.003) * bump), scene, "rtp", HOME)


def _pulse_at(plan, acc: np.ndarray, at_s: float = 1.0) -> np.ndarray:
    return double_integral(acc, len(plan.t), int(at_s * CONTROL_RATE_HZ))


def test_verify_velocity_ratio(scene, base_plan):
    """Joint 1 swung out and back (about the vertical axis, away from the phantom) at 1.1x its
    velocity limit, with acceleration and jerk well inside theirs."""
    samples = 400
    for factor, ok in ((1.1, False), (0.7, True)):
        peak = 2 * factor * LIM.velocity[0] / (samples * DT)  # velocity gain of one pulse = peak T / 2
        plan = _tampered(base_plan, 0, _pulse_at(base_plan, sin2_pulses(peak, samples), 0.9))
        if ok:
            verify_ok(plan, scene, "rtp", HOME)
        else:
            assert verify_refusal(plan, scene, "rtp", HOME) == {"verify.velocity_ratio"}


def test_verify_acceleration_ratio(scene, base_plan):
    samples = 100
    for peak, ok in ((1.1 * LIM.acceleration[0], False), (0.6 * LIM.acceleration[0], True)):
        plan = _tampered(base_plan, 0, _pulse_at(base_plan, sin2_pulses(peak, samples)))
        if ok:
            verify_ok(plan, scene, "rtp", HOME)
        else:
            assert verify_refusal(plan, scene, "rtp", HOME) == {"verify.acceleration_ratio"}


def test_verify_jerk_ratio(scene, base_plan):
    """Square acceleration pulses (+A, -A, -A, +A over 5 ms each): the jerk is A / dt at each
    edge, 2 A / dt in the middle, while the acceleration stays A and the velocity A * 5 ms.
    Kills the mutation that makes the jerk check unable to fail (issue 16)."""
    square = np.repeat([1.0, -1.0, -1.0, 1.0], 5)
    a_fail = 0.6 * LIM.jerk[0] * DT  # 2 A / dt = 1.2 x the jerk limit; A = 0.3 x the acceleration limit
    plan = _tampered(base_plan, 0, _pulse_at(base_plan, a_fail * square))
    assert verify_refusal(plan, scene, "rtp", HOME) == {"verify.jerk_ratio"}
    plan = _tampered(base_plan, 0, _pulse_at(base_plan, 0.3 * LIM.jerk[0] * DT * square))
    verify_ok(plan, scene, "rtp", HOME)


def _end_offset(n: int, v: list, end: str) -> np.ndarray:
    """Position offset (n,) whose step velocities are ``v`` at the start (then 0), or ``v`` reversed
    at the end (before it 0)."""
    steps = np.zeros(n - 1)
    if end == "first":
        steps[: len(v)] = v
    else:
        steps[len(steps) - len(v):] = v[::-1]
    return np.concatenate([[0.0], np.cumsum(steps) * DT])


@pytest.mark.parametrize("end", ["first", "last"])
def test_verify_end_velocity(scene, base_plan, end):
    """1.2 mrad/s on the first / last step only (the next steps 0.8, 0.4 mrad/s: an acceleration of
    0.4 rad/s^2, inside the end bound), against 0.8 mrad/s there."""
    n = len(base_plan.t)
    for v_end, ok in ((1.2e-3, False), (0.8e-3, True)):
        plan = _tampered(base_plan, 0, _end_offset(n, list(np.linspace(v_end, 0.0, 4)[:-1]), end))
        if ok:
            verify_ok(plan, scene, "rtp", HOME)
        else:
            assert verify_refusal(plan, scene, "rtp", HOME) == {"verify.end_velocity"}


@pytest.mark.parametrize("end", ["first", "last"])
def test_verify_end_acceleration(scene, base_plan, end):
    """0.8 rad/s^2 over the first / last step only (velocity 0.8 mrad/s, then held and braked at
    0.4 rad/s^2), against 0.3 rad/s^2."""
    n = len(base_plan.t)
    for a_end, ok in ((0.8, False), (0.3, True)):
        v1 = a_end * DT
        v = [0.0, v1, v1, 0.5 * v1] if end == "first" else [v1]
        plan = _tampered(base_plan, 0, _end_offset(n, v, end))
        if ok:
            verify_ok(plan, scene, "rtp", HOME)
        else:
            assert verify_refusal(plan, scene, "rtp", HOME) == {"verify.end_acceleration"}


# Stage 6 bug these tests found (fixed in 992e942): ``_geometry`` started from
# ``panda.collision.copy()``, which already holds the 44 SRDF pairs, so the pairs it added sat 44
# indices off its ``pairs`` list: margins on the wrong pairs (a plan 0.5 mm above the table, or
# 11 mm from the phantom under a 50 mm tool clearance, passed) and hits named after the wrong kind.


def _raised_table(scene: Scene, base_plan, above_patch: float) -> Scene:
    low = base_plan.report.check("collision.table.tactile_patch").value
    return Scene(low + above_patch, scene.phantom_vertices, scene.phantom_faces)


def test_verify_table_penetration(scene, base_plan):
    """The accepted plan checked against a table raised 2 mm above its lowest tool point: refused
    by a stage-6 collision check."""
    plan = (base_plan.t, base_plan.q)
    bad = verify_refusal(plan, _raised_table(scene, base_plan, 0.002), "rtp", HOME)
    assert bad and all(n.startswith("verify.collision.") for n in bad)
    verify_ok(plan, _raised_table(scene, base_plan, -0.02), "rtp", HOME)


def test_verify_table(scene, base_plan):
    """Stage 6 holds the tool to clearance_table_tool - check_step above the table."""
    margin = SAFETY.clearance_table_tool - SAFETY.check_step
    plan = (base_plan.t, base_plan.q)
    verify_ok(plan, _raised_table(scene, base_plan, -margin - 0.003), "rtp", HOME)
    assert verify_refusal(plan, _raised_table(scene, base_plan, -margin + 0.002), "rtp", HOME) == {
        "verify.collision.table"}


@pytest.mark.parametrize("group", ["arm", "tool"])
def test_verify_phantom(scene, base_plan, group):
    name, field = {"arm": ("collision.phantom.panda_link7", "clearance_phantom"),
                   "tool": ("collision.phantom.panda_rightfinger", "clearance_phantom_tool")}[group]
    d = base_plan.report.check(name).value + SAFETY.check_step  # stage 6's margin is the clearance - check_step
    plan = (base_plan.t, base_plan.q)
    verify_ok(plan, scene, "rtp", HOME, SAFETY.with_(**{field: d - 0.003}))
    assert verify_refusal(plan, scene, "rtp", HOME, SAFETY.with_(**{field: d + 0.003})) == {"verify.collision.phantom"}


def test_verify_phantom_penetration(base_plan):
    """The accepted plan checked against a dome the elbow sweeps through: refused by stage 6."""
    from deepmp_edge.core.robot import forward_kinematics

    elbow, _ = forward_kinematics(base_plan.q[len(base_plan.q) // 2], "panda_link4")
    v, f = dome_mesh(centre=elbow[:2], radius=0.12, height=elbow[2] + 0.03)
    bad = verify_refusal((base_plan.t, base_plan.q), Scene(0.0, v, f), "rtp", HOME)
    assert bad and all(n.startswith("verify.collision.") for n in bad)


def _fold(lam: float):
    return timed(promp.trajectory_to_weights(reach(HOME + lam * (SELF_HIT - HOME)), RTP), RTP, 6.0)


def test_verify_self_collision_refused(scene):
    t, q = _fold(1.0)
    bad = verify_refusal((t, q), scene, "rtp", q[0])
    assert "verify.collision.self" in bad and all(n.startswith("verify.collision.") for n in bad)
    t, q = _fold(0.8)
    verify_ok((t, q), scene, "rtp", q[0])


def test_verify_self_collision(scene):
    t, q = _fold(1.0)
    assert verify_refusal((t, q), scene, "rtp", q[0]) == {"verify.collision.self"}


def _press_then_release(press: float) -> np.ndarray:
    """Reach, press ``press`` deep late in the path, end pressing 2 mm."""
    return W(HOME, HOME, HOME, contact_pose(-0.05), contact_pose(-0.02), contact_pose(press),
             contact_pose(0.002), contact_pose(0.002))


def test_verify_transient_indentation(scene):
    """Pressed too deep for a moment late in the path, ending at 2 mm: only the lifted-finger test
    sees it (the ray-cast depth is taken at the end for RTP)."""
    t, q = timed(_press_then_release(0.03), RTP, 8.0)
    assert verify_refusal((t, q), scene, "rtp", q[0]) == {"verify.collision.indentation"}
    t, q = timed(_press_then_release(0.004), RTP, 8.0)
    verify_ok((t, q), scene, "rtp", q[0])


def test_verify_contact_depth(scene):
    t, q = timed(promp.trajectory_to_weights(reach(contact_pose(0.0095)), RTP), RTP, 6.0)
    bad = verify_refusal((t, q), scene, "rtp", q[0])
    assert "verify.contact.depth" in bad and bad <= {"verify.contact.depth", "verify.collision.indentation"}
    t, q = timed(promp.trajectory_to_weights(reach(contact_pose(0.006)), RTP), RTP, 6.0)
    verify_ok((t, q), scene, "rtp", q[0])


def test_verify_early_touch(scene):
    t, q = timed(_early(True), RTP, 8.0)
    exc = refusal(VerificationRefusal, verify_plan, (t, q), scene, "rtp", SAFETY, q[0])
    assert failed(exc.report) == {"verify.collision.early_touch"}
    c = exc.report.check("verify.collision.early_touch")
    assert c.value == 1.0 and " x " in c.detail and "at t = " in c.detail  # a hit, naming the pair and when
    t, q = timed(_early(False), RTP, 8.0)
    verify_ok((t, q), scene, "rtp", q[0])


def test_verify_transfer_windows(scene):
    from deepmp_edge.safety.start import condition_on_start

    def plan(dip):
        w, a = _transfer(dip)
        return timed(condition_on_start(w, a, RTP).weights, RTP, 8.0)  # starting in contact, as stage 1 makes it

    t, q = plan(0.0)
    verify_ok((t, q), scene, "transfer", q[0])
    assert verify_refusal((t, q), scene, "rtp", q[0]) == {"verify.collision.early_touch"}
    t, q = plan(1.4)
    assert verify_refusal((t, q), scene, "transfer", q[0]) == {"verify.collision.early_touch"}
    t, q = plan(0.8)
    verify_ok((t, q), scene, "transfer", q[0])


def test_verify_wpp_lift(scene):
    t, q = timed(promp.trajectory_to_weights(wpp_path(wpp_points(press_mid=-0.025)), WPP), WPP, 8.0)
    assert verify_refusal((t, q), scene, "wpp", q[0]) == {"verify.contact.lift"}
    t, q = timed(promp.trajectory_to_weights(wpp_path(wpp_points(press_mid=-0.01)), WPP), WPP, 8.0)
    verify_ok((t, q), scene, "wpp", q[0])
