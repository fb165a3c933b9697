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
an exam's wedge after a transfer checked   test_every_wedge_of_an_exam_is_checked_after_a_transfer
two wedges in one direction are refused    test_two_wedges_in_one_direction_fail_the_separation_rule
a flat mesh gets one small enclosing ball   test_a_flat_mesh_gets_one_small_ball_that_holds_it
height bound on a > 4096-cell grid         test_the_height_bound_of_a_grid_wider_than_its_lookup_table
tier one poses each geometry's spheres     test_tier_one_poses_each_geometrys_own_spheres
tier one without a phantom: +inf           test_tier_one_puts_a_missing_phantom_infinitely_far
stage 6 samples from first to last        test_stage_six_checks_samples_from_the_first_to_the_last_within_a_step
verify_plan names an unknown task          test_verify_plan_names_an_unknown_task
normal depth under a mesh's face 0        test_the_normal_depth_below_the_first_triangle_of_a_mesh
a table-only scene is planned              test_a_table_only_scene_is_planned_and_says_what_was_not_checked
the check-pose count states the step       test_the_check_pose_count_states_the_check_step
check poses mirror with the direction      test_the_check_poses_do_not_depend_on_the_direction_of_travel
a near link reports its fcl distance       test_a_link_near_the_phantom_reports_its_measured_distance
an early touch only fcl sees is refused     test_an_early_touch_between_the_fingers_vertices_is_found
the WPP lift check names where it lifts     test_the_wpp_lift_check_says_where_the_path_first_lifts
the start deviation bound is inclusive      test_the_start_deviation_bound_is_inclusive
projection grid and its excursion bound    test_the_projection_certificate_refines_its_grid_until_the_excursion_bound_fits
the QP banner never reaches stdout         test_the_qp_solver_banner_never_reaches_stdout
the input: weights or a (T>=2, 7) path     test_the_input_is_weights_or_a_trajectory_of_two_or_more_samples
make_safe: start shape, the card's prior   test_make_safe_checks_the_start_state_and_uses_the_cards_covariance
the card's covariance decides what moves    test_the_cards_covariance_decides_which_weights_meet_the_start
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
import re

import numpy as np
import pytest
from test_gate_rules import edited, failed, plan_doc, points  # noqa: F401  (plan_doc: a module fixture)
from test_task_checks import _contact, _wedge

from deepmp_edge.core.robot import HOME, inverse_kinematics
from deepmp_edge.planning.plan_file import plans_document
from deepmp_edge.safety import SafetyConfig, SafetyReport, Scene
from deepmp_edge.safety.gate import gate_plan_file
from deepmp_edge.safety.retime import _smooth
from deepmp_edge.safety.spheres import mesh_spheres, subdivide
from deepmp_edge.safety.task import TaskGoal, TaskRefusal, exam_checks, plan_file_checks, require, task_checks
from deepmp_edge.sim.dome import DOME_CENTRE, dome_mesh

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


def test_every_wedge_of_an_exam_is_checked_after_a_transfer(scene):
    """An exam whose first segment is a transfer (no task goal) still checks the wedge after it:
    a wedge that misses its goal fails seg01.task.wpp.end_distance by name; with its goal met every
    check passes."""
    q, goal = _wedge(None)
    n = len(q)
    both = np.concatenate([q, q])

    def meta(g):
        segs = [{"task": "transfer", "start_index": 0, "end_index": n - 1},
                {"task": "wpp", "task_goal": g.to_dict(), "start_index": n, "end_index": 2 * n - 1}]
        return {"task": "exam", "segments": segs, "exam": {"expected_wedges": 1, "allow_partial": False}}

    assert all(c.passed for c in plan_file_checks(meta(goal), both, scene, CFG))
    moved = TaskGoal("wpp", goal.goal + [0.0, 0.02, 0.0], start=goal.start)
    failed = {c.name for c in plan_file_checks(meta(moved), both, scene, CFG) if not c.passed}
    assert "seg01.task.wpp.end_distance" in failed and "exam.wedges" not in failed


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


def test_the_height_bound_of_a_grid_wider_than_its_lookup_table():
    """The phantom height bound over a rectangle of raster cells (a 2-D sparse table) on a grid of
    more than 4096 cells along an axis (a 30 m ramp at a 7 mm raster, 1 cell wide), where the
    block sizes are computed instead of looked up: the same maximum as a brute-force scan."""
    from deepmp_edge.safety.sphere_tier import height_bound

    y = np.linspace(0.0, 30.0, 301)
    v = np.concatenate([np.column_stack([np.zeros_like(y), y, 0.01 * y]),
                        np.column_stack([np.full_like(y, 1e-3), y, 0.01 * y])])
    n = len(y)
    f = np.concatenate([[[i, i + 1, n + i] for i in range(n - 1)], [[i + 1, n + i + 1, n + i] for i in range(n - 1)]])
    hb = height_bound(Scene(-1.0, v, f), res=0.007)
    assert hb.shape[1] > 4096
    base = hb.table[0][0]
    rng = np.random.default_rng(0)
    ya = rng.uniform(0.0, 29.0, 20)
    lo = np.column_stack([np.zeros(20), ya])
    hi = np.column_stack([np.full(20, 1e-3), ya + rng.uniform(0.0, 1.0, 20)])
    out = hb.max_over(lo, hi)
    i0 = np.floor((lo - hb.origin) / hb.res).astype(int)
    i1 = np.floor((hi - hb.origin) / hb.res).astype(int)
    brute = [base[a0:a1 + 1, b0:b1 + 1].max() for (a0, b0), (a1, b1) in zip(i0, i1)]
    np.testing.assert_array_equal(out, brute)
    assert np.all(out >= 0.01 * hi[:, 1] - 1e-12)  # bounds the ramp's height over each box


def test_tier_one_poses_each_geometrys_own_spheres():
    """TierOne.spheres(g, ks): geometry g's n_g spheres (no other geometry's), posed by its joint."""
    from deepmp_edge.safety.collision import joint_poses
    from deepmp_edge.safety.robot_geometry import robot_geometry
    from deepmp_edge.safety.sphere_tier import TierOne
    from deepmp_edge.safety.spheres import sphere_model

    geo, model = robot_geometry(), sphere_model()
    poses = joint_poses(np.stack([HOME, HOME + 0.1]))
    tier = TierOne(poses, Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)), geo, model)
    for g in (0, 5, len(geo.names) - 1):
        s = slice(model.starts[g], model.starts[g] + model.counts[g])
        c, r = tier.spheres(g, np.array([1]))
        assert c.shape == (1, model.counts[g], 3) and np.array_equal(r, model.radii[s])
        pose = poses[1, geo.joints[g]]
        np.testing.assert_allclose(c[0], model.centres[s] @ pose[:3, :3].T + pose[:3, 3], atol=1e-12)


def test_tier_one_puts_a_missing_phantom_infinitely_far():
    """Without a phantom (table-only scene) tier one's phantom bounds are +inf for every
    geometry, at every pose and from the spheres at any subset of poses."""
    from deepmp_edge.safety.collision import joint_poses
    from deepmp_edge.safety.robot_geometry import robot_geometry
    from deepmp_edge.safety.sphere_tier import TierOne
    from deepmp_edge.safety.spheres import sphere_model

    geo = robot_geometry()
    poses = joint_poses(np.stack([HOME, HOME + 0.1]))
    tier = TierOne(poses, Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)), geo, sphere_model(geo))
    for g in range(len(geo.names)):
        assert np.all(tier.phantom(g, 0.05) == np.inf)
        out = tier.phantom_spheres(g, np.array([1]), 0.05)
        assert out.shape == (1,) and out[0] == np.inf


# --------------------------------------------------------------------------------------- verify.py


def test_stage_six_checks_samples_from_the_first_to_the_last_within_a_step():
    """Stage 6's coal samples of a 1 kHz plan start at its first sample, end at its last, and no
    robot point moves more than verify_step (by the reach bound; plus at most one 1 ms sample's
    move, as the samples are taken at or before each step) between two of them."""
    from deepmp_edge.safety.verify import _check_samples, _reach_bounds

    s = np.linspace(0.0, 1.0, 1500)
    q = HOME + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * 0.5  # at rest at both ends
    step = CFG.verify_step
    idx = _check_samples(q, step)
    assert idx[0] == 0 and idx[-1] == len(q) - 1 and np.all(np.diff(idx) > 0)
    moves = np.abs(np.diff(q, axis=0)) @ _reach_bounds()
    cum = np.concatenate([[0.0], np.cumsum(moves)])
    assert np.all(np.diff(cum[idx]) <= step + moves.max() + 1e-12)
    assert len(idx) <= cum[-1] / step + 3  # and not every sample


def test_verify_plan_names_an_unknown_task():
    from deepmp_edge.safety import verify_plan

    t = np.arange(10) / 1000.0
    with pytest.raises(ValueError, match=r"task: expected one of .*'rtp'.*, got 'reach'"):
        verify_plan((t, np.repeat(HOME[None], 10, axis=0)), Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=int)),
                    "reach", CFG, HOME)


# ------------------------------------------------------------------------------------ ray_depth.py


def test_the_normal_depth_below_the_first_triangle_of_a_mesh():
    """A point under face 0 of a mesh (a plane tilted 30 degrees about x) is as deep along that
    face's normal as its vertical depth times cos 30; a point beside every face is measured
    vertically against the table."""
    from deepmp_edge.safety.ray_depth import normal_depth, vertical_depth

    t = np.tan(np.radians(30.0))
    v = np.array([[0.0, 0.0, 0.1], [0.1, 0.0, 0.1], [0.0, 0.1, 0.1 + 0.1 * t], [0.1, 0.1, 0.1 + 0.1 * t]])
    f = np.array([[0, 1, 2], [1, 3, 2]])
    p = np.array([[0.02, 0.03, 0.1], [0.5, 0.5, 0.01]])  # under face 0; beside the mesh, 1 cm above the table
    vd = vertical_depth(p, v, f, 0.0)
    np.testing.assert_allclose(vd, [0.03 * t, -0.01], atol=1e-12)
    np.testing.assert_allclose(normal_depth(p, v, f, 0.0), [0.03 * t * np.cos(np.radians(30.0)), -0.01], atol=1e-12)


# ------------------------------------------------------------------------------------ collision.py


def test_a_table_only_scene_is_planned_and_says_what_was_not_checked():
    """No phantom (no depth): stage 3 checks the table and self-collision only, states that the
    phantom and contact rules were not checked, and the plan is accepted."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety import make_safe
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    table = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    plan = make_safe(promp.trajectory_to_weights(reach(HOME + 0.4 * (contact_pose(0.002) - HOME)), cfg), HOME, table,
                     "rtp", CFG, cfg)
    rep = plan.report
    assert rep.passed and rep.check("contact.phantom_present").passed
    assert not [c for c in rep.checks if c.name.startswith(("collision.phantom.", "contact.rtp"))]


def test_the_check_pose_count_states_the_check_step(safe_plan):
    c = safe_plan.report.check("collision.check_poses")
    assert c.value > 10 and f"no point moves more than {CFG.check_step * 1000:g} mm between two" in c.detail


def test_the_check_poses_do_not_depend_on_the_direction_of_travel(scene):
    """Stage 3's check poses along the dome reach and along the same curve run backwards (weights
    in reverse basis order: q'(z) = q(1 - z)) are mirror images: a segment is checked more
    densely when either of its ends is near the skin, whichever way the finger moves."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety.check_grid import check_grid
    from deepmp_edge.safety.robot_geometry import robot_geometry
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), cfg)
    back = w.reshape(cfg.n_joints, cfg.n_basis)[:, ::-1].ravel()
    z = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(promp.weights_to_trajectory(back, cfg, z=z), promp.weights_to_trajectory(w, cfg, z=1 - z),
                               atol=1e-12)
    fwd = check_grid(w, cfg, robot_geometry(), scene, CFG)[0]
    rev = check_grid(back, cfg, robot_geometry(), scene, CFG)[0]
    assert len(fwd) == len(rev) > cfg.n_samples
    np.testing.assert_allclose(np.sort(1.0 - rev), fwd, atol=1e-12)


# ------------------------------------------------------------------------------ clearance_rules.py


def test_a_link_near_the_phantom_reports_its_measured_distance(scene):
    """A reach stopping 20 mm above the skin: the finger never comes within its clearance plus
    the margin (no candidate pose), but it is within the 50 mm report range, so the report gives
    its fcl distance at the nearest pose (finite, 20-45 mm), not a bound or infinity."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety import make_safe
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    plan = make_safe(promp.trajectory_to_weights(reach(contact_pose(-0.02)), cfg), HOME, scene, "rtp", CFG, cfg)
    values = {c.name: c.value for c in plan.report.checks if c.name.startswith("collision.phantom.")}
    assert all(np.isfinite(v) for v in values.values()), values
    assert 0.02 < values["collision.phantom.panda_rightfinger"] < 0.045


# -------------------------------------------------------------------------------- contact_rules.py


def test_the_wpp_lift_check_says_where_the_path_first_lifts(scene):
    """A wedge lifting 25 mm mid-path fails contact.wpp_lift and its detail names the first check
    pose (and its phase) that lifts; the accepted 10 mm-lift twin names none."""
    from deepmp_edge.safety import IndentationRefusal, make_safe
    from deepmp_edge.sim.dome import contact_pose
    from test_safety_rules import WPP, refusal, wpp_path, wpp_points

    start = contact_pose(0.002)
    exc = refusal(IndentationRefusal, make_safe, wpp_path(wpp_points(press_mid=-0.025)), start, scene, "wpp", CFG, WPP)
    lift = exc.report.check("contact.wpp_lift")
    assert not lift.passed and re.search(r"first at check \d+ \(phase 0\.\d{4}\)", lift.detail), lift.detail
    ok = make_safe(wpp_path(wpp_points(press_mid=-0.01)), start, scene, "wpp", CFG, WPP)
    assert ok.report.check("contact.wpp_lift").passed and "first at" not in ok.report.check("contact.wpp_lift").detail


def _needle_scene(apex: np.ndarray) -> Scene:
    """The dome plus a 1 mm needle standing on the table with its tip at ``apex``."""
    dv, df = dome_mesh()
    base = np.array([[apex[0] + 0.001 * np.cos(a), apex[1] + 0.001 * np.sin(a), 0.0] for a in (0.0, 2.1, 4.2)])
    o = len(dv)
    faces = [[o, o + 1, o + 3], [o + 1, o + 2, o + 3], [o + 2, o, o + 3], [o, o + 2, o + 1]]
    return Scene(0.0, np.vstack([dv, base, apex[None]]), np.vstack([df, faces]))


@pytest.mark.parametrize("tip", [0.002, -0.003])  # the needle's tip 2 mm into the patch / 3 mm below it
def test_an_early_touch_between_the_fingers_vertices_is_found(tip):
    """RTP: HOME, down to 8 cm over the table 15 cm beside the dome, back, and onto the dome. A
    needle's tip 2 mm into the middle of the tactile patch's lowest face at the dip touches it
    before the contact window although every finger vertex stays 80 mm above any surface: only
    the exact (fcl) check of the near poses sees it, and contact.rtp_early_touch refuses at that
    pose. The needle 3 mm lower is accepted."""
    from deepmp_edge.core.robot import inverse_kinematics
    from deepmp_edge.safety.collision import joint_poses
    from deepmp_edge.safety.contact_rules import contact_rules
    from deepmp_edge.safety.findings import Findings
    from deepmp_edge.safety.robot_geometry import robot_geometry
    from deepmp_edge.safety.sphere_tier import TierOne
    from deepmp_edge.safety.spheres import sphere_model
    from deepmp_edge.sim.dome import contact_pose

    geo = robot_geometry()
    dip = inverse_kinematics(np.array([DOME_CENTRE[0], DOME_CENTRE[1] + 0.15, 0.08]), axis=np.array([0.0, 0.0, -1.0]),
                             q0=HOME, rest_gain=0.5)
    knots = np.array([HOME, dip, HOME, contact_pose(0.002)])
    u = np.linspace(0, 3, 121)
    q = np.column_stack([np.interp(u, np.arange(4), knots[:, j]) for j in range(7)])
    poses = joint_poses(q)
    g = geo.names.index("tactile_patch")
    box = poses[40, 7] @ geo.box_poses[g]  # the patch at the dip (u = 1)
    axis, sign = min(((a, s) for a in range(3) for s in (-1, 1)), key=lambda x: x[1] * box[2, x[0]])
    normal = sign * box[:3, axis]  # the outward normal of its lowest face
    centre = box[:3, 3] + sign * geo.boxes[g][axis] * box[:3, axis]
    scene = _needle_scene(centre - tip * normal)
    found = Findings(u / 3)
    contact_rules(found, geo, poses, q, scene, TierOne(poses, scene, geo, sphere_model(geo)), "rtp", CFG)
    early = next(c for c in found.checks if c.name == "contact.rtp_early_touch")
    assert early.value < -0.05  # the deepest finger vertex before the window: far above any surface
    if tip > 0:
        assert not early.passed and "first at check 40" in early.detail
        assert [c.name for c in found.checks if not c.passed] == ["contact.rtp_early_touch"]
        assert "outside the contact window" in found.refusals[0][1]
    else:
        assert all(c.passed for c in found.checks) and not found.refusals


# ---------------------------------------------------------------------------------------- start.py


def test_the_start_deviation_bound_is_inclusive(scene):
    """A prediction that starts exactly max_start_deviation from the robot's state is accepted;
    a bound 1e-9 rad tighter refuses it naming start.deviation."""
    from deepmp_edge.core import promp
    from deepmp_edge.core.robot import load_panda
    from deepmp_edge.safety import StartStateRefusal
    from deepmp_edge.safety.findings import Draft
    from deepmp_edge.safety.start import StartStage
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    weights = promp.trajectory_to_weights(reach(contact_pose(0.002)), cfg)  # the dome reach from HOME
    start = HOME + np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # 20 mrad from where the reach starts

    def run(config):
        return StartStage().run(Draft(weights, start, scene, "rtp", config, cfg, load_panda().limits))

    dev = run(CFG).checks[0].value
    assert 0.01 < dev < CFG.max_start_deviation
    at = run(CFG.with_(max_start_deviation=dev))
    assert at.refusal is None and at.checks[0].name == "start.deviation" and at.checks[0].passed
    past = run(CFG.with_(max_start_deviation=dev - 1e-9))
    assert past.refusal[0] is StartStateRefusal and [c.name for c in past.checks if not c.passed] == ["start.deviation"]


# ----------------------------------------------------------------------------------- projection.py


def test_the_projection_certificate_refines_its_grid_until_the_excursion_bound_fits():
    """The limit certificate bounds the motion between grid points by dz^2 / 8 L^2 spread (dz = 1 /
    (G - 1)); when that is not below margin / 2 on 300 points the grid is refined to 2 G - 1 = 599
    (every old point kept), where it is, and the bound reported is the refined grid's."""
    from deepmp_edge.core import promp
    from deepmp_edge.core.robot import load_panda
    from deepmp_edge.safety.projection import curvature_constant, project_weights
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    lim = load_panda().limits
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), cfg)
    wj = w.reshape(cfg.n_joints, -1)
    spread = np.abs(wj - wj.mean(axis=1, keepdims=True)).max(axis=1)

    def bound(g):
        return (1.0 / (g - 1)) ** 2 / 8.0 * curvature_constant(cfg) * spread

    coarse = project_weights(w, HOME, cfg, lim.lower, lim.upper, margin=0.02)
    assert coarse.grid == 300 and coarse.projected_joints == ()
    np.testing.assert_allclose(coarse.excursion_bound, bound(300), rtol=1e-12)
    margin = float(bound(300).max())  # 300 points cannot certify half of it, 599 can
    fine = project_weights(w, HOME, cfg, lim.lower, lim.upper, margin=margin)
    assert fine.grid == 599 and np.all(fine.excursion_bound < margin / 2)
    np.testing.assert_allclose(fine.excursion_bound, bound(599), rtol=1e-12)


def test_the_qp_solver_banner_never_reaches_stdout(capfd):
    """qpOASES prints a licence banner on each new solver's first solve; the projection silences
    it for every solver size (here two sizes no other test uses), so a plan's stdout stays clean."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety.projection import _matrices, solve_joint_qp

    cfg = promp.ProMPConfig.for_task("rtp")
    capfd.readouterr()
    for grid in (37, 41):
        _, hess, a = _matrices(cfg, grid)
        lba = np.r_[np.full(grid, -1.0), 0.0]
        uba = np.r_[np.full(grid, 1.0), 0.0]
        w = solve_joint_qp(np.zeros(cfg.n_basis), hess, a, lba, uba)
        assert np.all(np.isfinite(w))
    out, _ = capfd.readouterr()
    assert "qpOASES" not in out, out


# ------------------------------------------------------------------------------------- pipeline.py


def test_the_input_is_weights_or_a_trajectory_of_two_or_more_samples():
    """The input is weights (7 N) or a (T >= 2, 7) trajectory, fitted; anything else is refused
    with a ValueError that names the expected and the given shape."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety.pipeline import _weights_of

    cfg = promp.ProMPConfig.for_task("rtp")
    two = np.stack([HOME, HOME + 0.05])
    w, kind = _weights_of(two, cfg)
    assert w.shape == (cfg.n_weights,) and kind == "trajectory (2 samples, ridge fit)"
    q = promp.weights_to_trajectory(w, cfg, z=np.array([0.0, 1.0]))
    np.testing.assert_allclose(q, two, atol=0.01)
    for bad in (HOME[None], np.zeros((5, 6))):
        with pytest.raises(ValueError, match=re.escape(f"expected a (T, 7) trajectory, got {bad.shape}")):
            _weights_of(bad, cfg)


def test_make_safe_checks_the_start_state_and_uses_the_cards_covariance(scene, safe_plan):
    """A 6-joint start state is an input error naming start_state (not a failure deep inside a
    stage); a weight covariance given with the weights conditions the start on it (the report
    says which prior), the default is the isotropic one."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety import make_safe
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    w = promp.trajectory_to_weights(reach(HOME + 0.4 * (contact_pose(0.002) - HOME)), cfg)
    with pytest.raises(ValueError, match=re.escape("start_state: expected shape (7), got (6,)")):
        make_safe(w, HOME[:6], scene, "rtp", CFG, cfg)
    assert safe_plan.report.corrections["start_prior"] == "isotropic"
    carded = make_safe(w, HOME, scene, "rtp", CFG, cfg, weight_cov=1e-4 * np.eye(cfg.n_weights))
    assert carded.report.passed and carded.report.corrections["start_prior"] == "model-card covariance"


def test_the_cards_covariance_decides_which_weights_meet_the_start():
    """Conditioned on q(0) with a model-card covariance that lets only the first 3 basis weights
    of each joint move (variance 1e-4; 1e-12 for the rest), the others stay put: the isotropic
    floor added for rank-deficient cards is (1e-3 prior_std)^2, not the prior itself."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety.start import condition_on_start
    from deepmp_edge.sim.dome import contact_pose, reach

    cfg = promp.ProMPConfig.for_task("rtp")
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), cfg)
    var = np.full((cfg.n_joints, cfg.n_basis), 1e-12)
    var[:, :3] = 1e-4
    start = HOME + 0.02
    res = condition_on_start(w, start, cfg, np.diag(var.ravel()), prior_std=0.1)
    assert res.prior == "model-card covariance"
    np.testing.assert_allclose(promp.weights_to_trajectory(res.weights, cfg, z=np.zeros(1))[0], start, atol=1e-4)
    moved = np.abs(res.weights - w).reshape(cfg.n_joints, cfg.n_basis)
    assert moved[:, 3:].max() <= 1e-6 * moved[:, :3].max()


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
    assert all(c.detail for c in res.report.checks), [c.name for c in res.report.checks if not c.detail]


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
    verdict = res.report.check("gate.recorded_verdict")
    assert failed(res) == {"gate.recorded_verdict"} and (verdict.value, verdict.limit) == (1.0, 0.0)
