"""Mutation testing of the motion-safety stage and the verify-plan gate (issue 16): ``make mutation``.

mutmut cannot run in the repository itself: ``safety/`` is installed as ``deepmp_edge.safety``
through a setuptools package-dir mapping, and mutmut imports mutated code by the module name of
its path (``safety/verify.py`` would be ``safety.verify``, which no test imports). So this script

1. stages a copy of the COMMITTED tree (``git archive HEAD``; work in progress never enters a
   score) under ``out/mutation/stage`` with the installed layout: ``safety/`` ->
   ``deepmp_edge/safety/`` (``export/`` and ``zoo/`` likewise), the repository never touched;
2. writes the ``[tool.mutmut]`` section into the stage's ``pyproject.toml``: the whole package is
   copied (``source_paths``), only the chosen ``deepmp_edge/safety/*.py`` files are mutated
   (``only_mutate``), and the tests are every safety test file (``tests/safety/test_*.py`` and
   ``tests/cli/test_safety_cli.py``) less the :data:`DESELECT`-ed long property tests (``--fuzz``
   runs those). Each mutant runs only the tests that executed its function in mutmut's stats run,
   fastest first, stopping at the first failure;
3. generates every mutant of the files (:func:`generate`), then chooses what to run (the DESIGN):

   * a **stratified random sample** (``--sample``, default :data:`SAMPLE` = 300, seed ``--seed``
     :data:`SEED`): every file of :data:`DEFAULT_FILES` is a stratum, given :data:`MIN_PER_FILE`
     mutants plus a share of the rest of the sample proportional to its mutant count; the score
     of each file is estimated with a 95 % Wilson interval, that of the whole of ``safety/`` by
     the stratified estimate (each file weighted by its mutant count) with a Wilson interval at
     the design's effective sample size; the sample's mutants in :data:`RULE_FUNCTIONS` (the
     functions that carry issue 16's rules) are scored apart;
   * optionally the **census** of named functions (``--census 'gate.looser_fields'``): every
     mutant of them, scored exactly. None by default: it does not fit the hour (below);

   the sample size is set by a pilot (``--pilot``: seconds per killed and per surviving mutant,
   recorded in ``benchmarks/results/mutation-pilot.txt``): 15 s per mutant on average at load
   8-9 (killed 7.7 s, survived 40 s), so 300 mutants with 2 workers take ~40 min plus ~10 min of
   staging, mutmut's stats and clean runs and the timeout re-runs: about an hour;
4. runs ``mutmut run --max-children JOBS`` under ``nice`` on the chosen names, then re-runs every
   mutant that ran out of time (or was killed by a signal, which mutmut reports as "segfault")
   with a :data:`RETRY_MULTIPLIER` times larger budget: a timeout is never counted as a kill;
5. reads every result and ``mutmut show`` for each survivor, and writes
   ``benchmarks/results/mutation.md``: scope, design, date, commit, counts, the estimates with
   their intervals, the census, every surviving mutant with its diff and its fate: listed in
   :data:`EQUIVALENT` (why no test can kill it) or in :data:`KILLED_AFTER` (the test added after
   the run that kills it, checked by applying the mutant by hand to a private copy);
6. with ``--fuzz``, also runs the property-based tests with hypothesis statistics and records how
   many cases each ran and that none failed.

Usage::

    .venv/bin/python benchmarks/mutation.py --fuzz             # the design (make mutation), ~1 h on 2 cores
    .venv/bin/python benchmarks/mutation.py --pilot --files gate.py task.py --sample 60
    .venv/bin/python benchmarks/mutation.py --report-only      # rewrite the report from the last run

Not part of CI (long); ``make test`` runs the tests that kill the mutants.
"""

from __future__ import annotations

import argparse
import datetime as dt
import fnmatch
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import tarfile
import time
from collections import Counter, defaultdict
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "mutation"
STAGE = OUT / "stage"
RESULT = ROOT / "benchmarks" / "results" / "mutation.md"
PILOT = ROOT / "benchmarks" / "results" / "mutation-pilot.txt"
SAMPLE_LIST = ROOT / "benchmarks" / "results" / "mutation-sample.txt"
PKG = "deepmp_edge.safety."

#: The safety stage and the gate: every file of safety/ with rules in it (scene.py, report.py,
#: findings.py, config.py, plan_io.py, plan_schema.py, plan_bag.py and robot_geometry.py hold data
#: and I/O, mutated only when named).
DEFAULT_FILES = ("start.py", "projection.py", "collision.py", "check_grid.py", "sphere_tier.py", "mesh_tier.py",
                 "clearance_rules.py", "contact_rules.py",
                 "spheres.py", "retime.py", "verify.py", "coal_model.py", "ray_depth.py", "pipeline.py", "gate.py",
                 "task.py")

#: The tests: every safety test file (globs, expanded in the stage).
DEFAULT_TESTS = ("tests/safety/test_*.py", "tests/cli/test_safety_cli.py")

#: Left out of the mutant runs: the long property-based tests (15-20 s each), which every
#: SURVIVING mutant of a function they execute would pay for again; ``--fuzz`` runs them on the
#: working tree and records their case counts. A mutant they alone would kill counts as survived
#: here (the score is a lower bound) and gets a single-fault test of its own.
DESELECT = ("tests/safety/test_gate_property.py::test_the_gate_never_accepts_an_unsafe_mutant",
            "tests/safety/test_safety_parts.py::test_projection_is_the_qp_optimum")

#: The design's defaults, sized by the pilot (benchmarks/results/mutation-pilot.txt).
SAMPLE = 300
MIN_PER_FILE = 10
SEED = 16

#: The functions that carry the rules listed in issue 16 (``file.function`` globs): the sample's
#: mutants in them are scored apart ("the rules", target 100 %).
RULE_FUNCTIONS = ("start.check_start_state", "start.condition_on_start", "start.StartStage.run",
                  "projection.project_weights", "projection.solve_joint_qp", "projection.ProjectionStage.run",
                  "collision._run_collision", "clearance_rules.table_rule", "clearance_rules.phantom_rule",
                  "clearance_rules.self_rule", "contact_rules.contact_rules", "contact_rules.tactile_depths",
                  "retime._run_retime", "retime.speed_caps", "retime.contact_speed_profile", "verify._run_verify",
                  "gate.looser_fields", "gate.derivative_checks", "gate.gate_plan_file", "task.task_checks",
                  "task.exam_checks", "task.plan_file_checks", "task.require")

#: Functions run in full (the census, ``--census``), scored exactly. None by default: the rule
#: functions alone hold 3,036 mutants at bea8e89, ~6 h on 2 workers at the pilot's 15 s per mutant.
CENSUS = ()

#: Not generated: string-literal mutations (XX-wrapped, case, method swaps) change messages and
#: details, not rules.
DISABLED_TYPES = ("string.wrap", "string.upper", "string.lower", "string.method.swap")

#: mutmut's CPU budget per mutant is (tests' stats-run time + 1 s) x this x 2; timeouts are re-run
#: with RETRY_MULTIPLIER x that.
TIMEOUT_MULTIPLIER = 5.0
RETRY_MULTIPLIER = 6.0

#: The property-based tests whose case counts ``--fuzz`` records.
FUZZ_TESTS = ("tests/safety/test_safety_pipeline.py::test_every_accepted_plan_is_executable_and_every_refusal_names_a_reason",
              "tests/safety/test_safety_parts.py::test_projection_is_the_qp_optimum", "tests/safety/test_gate_property.py")

#: Surviving mutants that no test can kill, keyed by (file or ``file.function``, the mutated line
#: as ``mutmut show`` prints it after "+", stripped): the reason. Keyed by the line, not the mutant
#: number, which changes whenever the file does.
EQUIVALENT: dict[tuple[str, str], str] = {
    ("gate.py", "elif name in LOOSER_IF_LARGER and v >= ref * (1 + 1e-12):"):
        "differs only for a recorded value equal to ref * (1 + 1e-12) to the last bit: the edge of the relative "
        "tolerance that absorbs JSON round-off, not a safety bound; either side of it is the same rule",
    ("gate.py", "elif name in LOOSER_IF_SMALLER and v <= ref * (1 - 1e-12):"):
        "the same tolerance edge for the fields where smaller is looser",
    ("gate.py", "part = SafetyReport(task, None, list(start))"):
        "the per-segment report only collects stage 6's checks (verify_plan appends them), which the gate copies "
        "into its own report; nothing reads the segment report's config",
    ("sphere_tier.box_bounds", "overlap = np.all((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] < hi[:, pa]), axis=2)"):
        "differs only when one posed box's minimum equals another's maximum to the last bit (boxes exactly touching); "
        "posed vertices are products of forward kinematics, and no test pose can be built to hit that tie on purpose",
    ("spheres.subdivide", "out.append(pts.reshape(-2, 3, 3))"):
        "numpy (2.4) takes any negative dimension in reshape as the inferred one: the same array",
    ("spheres._geometry_key", "h.update(np.ascontiguousarray(geo.boxes[g], dtype=None).tobytes())"):
        "the boxes are float64 arrays already (robot_geometry), so dtype=None hashes the same bytes",
    ("mesh_tier._vertex_normals", "np.minimum.at(cos, f.ravel(), np.where(np.linalg.norm(np.repeat(n, 3, axis=0), "
                                  "axis=1) > 0, dots, 2.0))"):
        "cos starts at 1 and is clipped to at most 1: a degenerate face's entry (1.0 or 2.0) can never lower it",
    ("mesh_tier._bvh", "m.addSubModel(np.ascontiguousarray(v, ), np.ascontiguousarray(f, dtype=np.int64))"):
        "both callers pass float64 vertices (the robot meshes, and Scene, which converts the phantom's to float)",
    ("retime._run_toppra", "out = promp.weights_to_trajectory(None, cfg, z=s, order=order)"):
        "the off-grid branch of the TOPP-RA path is unreachable: TOPP-RA is given the grid (gridpoints=grid) and "
        "evaluates the path only there (orders 0-2), which the on-grid branch serves",
    ("retime._run_retime", "on_grid = None"):
        "_run_toppra computes the same grid derivatives itself when given None (its default): the same numbers, "
        "only computed once per attempt",
    ("projection.ProjectionStage.run", 'found.add("limits.qp", 0.0, 1.0, None, str(exc))'):
        "Findings.add stores bool(passed), and bool(None) is False: the same failed check",
    ("projection.project_weights", "corr = float(np.max(np.abs(phi @ (w - w_in).T))) if (projected) or True else 0.0"):
        "with no joint projected w is an exact copy of w_in, so the computed correction is exactly 0.0 as well",
    ("clearance_rules.table_rule", "refine(np.flatnonzero(tb <= thr))"):
        "also refines (exact fcl check) a pose whose tier-one bound equals the threshold to the last bit; the bound "
        "is a lower bound, so that check can only confirm the clearance: the same verdicts, one more fcl call",
    ("clearance_rules.table_rule", "ks = np.flatnonzero(~exact & (tb <= best))"):
        "also computes exactly a pose whose bound equals the lowest exact height: its exact height is >= that bound, "
        "so the minimum, the first pose below the clearance (every pose below clearance + margin is exact already) "
        "and the verdict are the same",
    ("check_grid._select_phases", "qf = promp.basis_on_grid(cfg, len(fine)) @ np.asarray(weights, ).reshape(cfg.n_joints, "
                                  "cfg.n_basis).T"):
        "stage 3 gets the projected weights, a float64 array already: dtype=float converts nothing",
    ("gate.gate_plan_file", 'scene = Scene(0.0, np.zeros((0, 4)), np.zeros((0, 3), dtype=np.int64), source="table only")'):
        "Scene reshapes its vertices to (-1, 3), and an empty (0, 4) array becomes the same empty (0, 3) one",
    ("ray_depth._top_hits", "inside = np.all((p[:, None, :2] >= lo[None] - 1e-12) & (p[:, None, :2] <= hi[None] + "
                            "1.000000000001), axis=2)"):
        "the footprint-box test only preselects (point, face) pairs for the exact barycentric test; a box 1 m wider "
        "admits more candidates, which that test rejects: the same hits",
    ("verify._run_verify", 'fails.append(f"{name} {value:.4g} vs limit {limit:.4g}" + (f" ({detail})" if (detail) or '
                           'True else ""))'):
        "every stage-6 check passes a non-empty detail (test_safety_rules.py::test_the_unmodified_inputs_are_accepted "
        "asserts it), so the reason gets ' (detail)' either way",
    ("coal_model._broadphase", "return lb < margins[None] + 1e-3"):
        "the broadphase only preselects pairs for coal's exact check; a pair whose lower bound equals its margin + 1 mm "
        "to the last bit is at least 1 mm beyond its margin, which coal would confirm: the same hits",
}

#: Survivors killed by tests added after the run: (test, how it was checked). "applied": the
#: mutant applied by hand (``mutmut apply``) to a private copy of the staged tree, the test red
#: there and green on the unmutated copy.
KILLED_AFTER: dict[tuple[str, str], tuple[str, str]] = {
    # the pilot's survivors (benchmarks/results/mutation-pilot.txt), killed before the recorded run
    ('task.TaskGoal.from_dict', 'if not isinstance(d, dict) or "task" not in d and "goal" not in d:'):
        ('tests/safety/test_mutation_kills.py::test_task_goal_from_dict_needs_both_task_and_goal', "applied"),
    ('task.task_checks', 'checks.append(Check("task.wpp.end_distance", None, config.task_end_tolerance, d1 <= config.task_end_tolerance,'):
        ('tests/safety/test_mutation_kills.py::test_wedge_checks_report_the_value_and_limit_they_judge', "applied"),
    ('task.task_checks', '))'):
        ('tests/safety/test_mutation_kills.py::test_wedge_checks_report_the_value_and_limit_they_judge (every check has a detail)', "applied"),
    ('task.task_checks', 'frac = float((seg * (touching[1:] & touching[:-1])).sum() / length) if length >= 0 else 0.0'):
        ('tests/safety/test_mutation_kills.py::test_a_wedge_that_does_not_move_has_no_contact_fraction', "applied"),
    ('task.task_checks', 'f"share of the path length {lo / 1e3:g}-{hi * 1e3:g} mm deep along the normal; minimum"))'):
        ('tests/safety/test_mutation_kills.py::test_contact_fraction_detail_names_the_depth_band_in_mm', "applied"),
    ('task.task_checks', 'f"share of the path length {lo * 1001.0:g}-{hi * 1e3:g} mm deep along the normal; minimum"))'):
        ('tests/safety/test_mutation_kills.py::test_contact_fraction_detail_names_the_depth_band_in_mm', "applied"),
    ('task.task_checks', 'checks.append(Check("task.wpp.length_fraction", None, config.task_min_length_fraction,'):
        ('tests/safety/test_mutation_kills.py::test_wedge_checks_report_the_value_and_limit_they_judge', "applied"),
    ('task.task_checks', 'checks.append(Check("task.wpp.lateral", lateral, None,'):
        ('tests/safety/test_mutation_kills.py::test_wedge_checks_report_the_value_and_limit_they_judge', "applied"),
    ('task.require', 'report.add(c.value, c.limit, c.passed, c.detail)'):
        ('tests/safety/test_mutation_kills.py::test_require_records_every_check_and_names_the_first_failure', "applied"),
    ('task.plan_file_checks', 'None)'):
        ('tests/safety/test_mutation_kills.py::test_a_partial_exam_is_accepted_only_when_the_file_allows_it', "applied"),
    ('gate._segments', 'return [(rep["task"], 1, n_points - 1, rep.get("start_state", []))]'):
        ('tests/safety/test_mutation_kills.py::test_the_gate_checks_the_first_point_against_the_start_state', "applied"),
    ('gate.gate_plan_file', 'report = SafetyReport("unknown", None, [])'):
        ('tests/safety/test_mutation_kills.py::test_the_gate_report_records_the_judging_config', "applied"),
    ('gate.gate_plan_file', 'verdicts = [rec.get("passed")] + ([sg["safety_report"].get(None) for sg in meta["segments"]]'):
        ('tests/safety/test_mutation_kills.py::test_an_exam_file_passes_only_if_every_segment_was_accepted', "applied"),
    # survivors of the recorded run
    ('task.exam_checks', '"wedge paths in the plan; minimum" + (" (partial exam allowed)" if (allow_partial) or True else ""))]'):
        ('tests/safety/test_mutation_kills.py::test_a_partial_exam_is_accepted_only_when_the_file_allows_it', 'applied'),
    ('task.exam_checks', 'if n > 2:'):
        ('tests/safety/test_mutation_kills.py::test_two_wedges_in_one_direction_fail_the_separation_rule', 'applied'),
    ('spheres._ball', 'c = None'):
        ('tests/safety/test_mutation_kills.py::test_a_flat_mesh_gets_one_small_ball_that_holds_it', 'applied; no test reached _ball in the run'),
    ('spheres._ball', 'c = c + (far + c) / (i + 2)'):
        ('tests/safety/test_mutation_kills.py::test_a_flat_mesh_gets_one_small_ball_that_holds_it', 'applied; no test reached _ball in the run'),
    ('spheres._ball', 'r = float(np.sqrt(((points - c) ** 3).sum(axis=1).max()))'):
        ('tests/safety/test_mutation_kills.py::test_a_flat_mesh_gets_one_small_ball_that_holds_it', 'applied; no test reached _ball in the run'),
    ('task.plan_file_checks', 'checks.append(Check(prefix + c.name, c.value, c.limit, c.passed, None))'):
        ('tests/safety/test_mutation_kills.py::test_an_exam_segment_keeps_its_task_checks_under_its_prefix', 'applied'),
    ('retime._smooth', 'first = int(np.flatnonzero(y > 0)[1]) - 1'):
        ('tests/safety/test_mutation_kills.py::test_the_time_law_smoothing_bounds_the_jerk_at_both_ends', 'applied'),
    ('retime._smooth', 'last = int(np.flatnonzero(y < 1)[-1]) - 1'):
        ('tests/safety/test_mutation_kills.py::test_the_time_law_smoothing_bounds_the_jerk_at_both_ends[4]', 'applied'),
    ('spheres._finish', 'bc.append(None)'):
        ('tests/safety/test_spheres.py (existing)', "a fork artifact: mutmut's worker inherits the sphere model its parent cached (lru_cache) in the stats run, so the mutant never ran; applied by hand, the existing tests fail in a fresh process"),
    ('spheres._finish', 'br.append(None)'):
        ('tests/safety/test_spheres.py (existing)', "a fork artifact: mutmut's worker inherits the sphere model its parent cached (lru_cache) in the stats run, so the mutant never ran; applied by hand, the existing tests fail in a fresh process"),
    ('spheres.cache_dir', 'return Path(env) if (env) or True else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "deepmp-edge"'):
        ('tests/safety/test_spheres.py (existing)', "a fork artifact: mutmut's worker inherits the sphere model its parent cached (lru_cache) in the stats run, so the mutant never ran; applied by hand, the existing tests fail in a fresh process"),
    ('retime._run_retime', 't=np.arange(len(s)) * dt, s=None, q=q, qd=qd, qdd=qdd, topp_duration=topp_t, attempts=attempt'):
        ('tests/safety/test_mutation_kills.py::test_a_safe_plan_carries_the_phase_of_each_sample', 'applied'),
    ('retime._run_retime', 'f"s; TOPP-RA {topp_t:.3f} s + 2 x {window * 1001:.0f} ms filter, attempt {attempt}")'):
        ('tests/safety/test_mutation_kills.py::test_the_retime_check_states_the_filter_it_applied', 'applied'),
    ('start.StartStage.run', 'ok = dev < config.max_start_deviation'):
        ('tests/safety/test_mutation_kills.py::test_the_start_deviation_bound_is_inclusive', 'applied'),
    ('pipeline._weights_of', 'if a.shape[1] != N_JOINTS or a.shape[0] < 3:'):
        ('tests/safety/test_mutation_kills.py::test_the_input_is_weights_or_a_trajectory_of_two_or_more_samples', 'applied'),
    ('pipeline._weights_of', 'raise ValueError(None)'):
        ('tests/safety/test_mutation_kills.py::test_the_input_is_weights_or_a_trajectory_of_two_or_more_samples', 'applied'),
    ('pipeline.make_safe', 'start = as_array("start_state", start_state, shape=None)'):
        ('tests/safety/test_mutation_kills.py::test_make_safe_checks_the_start_state_and_uses_the_cards_covariance', 'applied'),
    ('pipeline.make_safe', 'draft = Draft(w_in, start, scene, task, config, cfg, load_panda().limits, )'):
        ('tests/safety/test_mutation_kills.py::test_make_safe_checks_the_start_state_and_uses_the_cards_covariance', 'applied'),
    ('projection.project_weights', 'dz = 1.0 / (grid + 1)'):
        ('tests/safety/test_mutation_kills.py::test_the_projection_certificate_refines_its_grid_until_the_excursion_bound_fits', 'applied'),
    ('projection.project_weights', 'grid = 2 * grid - 2'):
        ('tests/safety/test_mutation_kills.py::test_the_projection_certificate_refines_its_grid_until_the_excursion_bound_fits', 'applied'),
    ('start.condition_on_start', 'cov = 0.5 * (weight_cov + weight_cov.T) + (1.001 * prior_std) ** 2 * np.eye(config.n_weights)'):
        ('tests/safety/test_mutation_kills.py::test_the_cards_covariance_decides_which_weights_meet_the_start', 'applied'),
    ('contact_rules.contact_rules', 'f"highest contact point above the surface along the path, m; {where(None)}")'):
        ('tests/safety/test_mutation_kills.py::test_the_wpp_lift_check_says_where_the_path_first_lifts', 'applied'),
    ('contact_rules.contact_rules', 'for kk in np.flatnonzero(None):'):
        ('tests/safety/test_mutation_kills.py::test_an_early_touch_between_the_fingers_vertices_is_found', 'applied'),
    ('collision._run_collision', 'contact_gap = np.full(k_n, None)'):
        ('tests/safety/test_mutation_kills.py::test_a_table_only_scene_is_planned_and_says_what_was_not_checked', 'applied'),
    ('collision._run_collision', 'f"poses checked (no point moves more than {config.check_step / 1000:g} mm between two); "'):
        ('tests/safety/test_mutation_kills.py::test_the_check_pose_count_states_the_check_step', 'applied'),
    ('clearance_rules.phantom_rule', 'if kb in measured:'):
        ('tests/safety/test_mutation_kills.py::test_a_link_near_the_phantom_reports_its_measured_distance', 'applied'),
    ('check_grid._select_phases', 'near = np.minimum(gap[:+1], gap[1:]) < config.approach_distance'):
        ('tests/safety/test_mutation_kills.py::test_the_check_poses_do_not_depend_on_the_direction_of_travel', 'applied'),
    ('gate.gate_plan_file', 'check("gate.recorded_verdict", float(sum(v is not True for v in verdicts)), 1.0, all(v is True for v in verdicts),'):
        ('tests/safety/test_mutation_kills.py::test_an_exam_file_passes_only_if_every_segment_was_accepted', 'applied'),
    ('gate.gate_plan_file', 'check(f"gate.{name}", value, limit, ok, )'):
        ('tests/safety/test_mutation_kills.py::test_the_gate_report_records_the_judging_config (every check has a detail)', 'applied'),
    ('sphere_tier.TierOne.phantom_spheres', 'return np.full(None, np.inf)'):
        ('tests/safety/test_mutation_kills.py::test_tier_one_puts_a_missing_phantom_infinitely_far', 'applied'),
    ('sphere_tier.HeightBound.max_over', 'lb = _LOG2[b1 - b0 + 1] if ny < len(_LOG2) else np.floor(None).astype(np.int64)'):
        ('tests/safety/test_mutation_kills.py::test_the_height_bound_of_a_grid_wider_than_its_lookup_table', 'applied'),
    ('sphere_tier.TierOne.phantom_ball', 'return np.full(np.inf)'):
        ('tests/safety/test_mutation_kills.py::test_tier_one_puts_a_missing_phantom_infinitely_far', 'applied'),
    ('sphere_tier.TierOne.spheres', 's = slice(self.model.starts[g] + self.model.counts[g])'):
        ('tests/safety/test_mutation_kills.py::test_tier_one_poses_each_geometrys_own_spheres', 'applied'),
    ('ray_depth.normal_depth', 'hit = face > 0'):
        ('tests/safety/test_mutation_kills.py::test_the_normal_depth_below_the_first_triangle_of_a_mesh', 'applied'),
    ('verify._check_samples', 'idx = np.unique(np.searchsorted(cum, np.arange(0.0, cum[-1] + step, step), side="right") - 2)'):
        ('tests/safety/test_mutation_kills.py::test_stage_six_checks_samples_from_the_first_to_the_last_within_a_step', 'applied'),
    ('verify._run_verify', 'raise ValueError(None)'):
        ('tests/safety/test_mutation_kills.py::test_verify_plan_names_an_unknown_task', 'applied'),
    ('projection.solve_joint_qp', 'with _quiet_stdout(None):  # qpOASES prints a licence banner on its first solve'):
        ('tests/safety/test_mutation_kills.py::test_the_qp_solver_banner_never_reaches_stdout', 'applied'),
    ('task.plan_file_checks', 'break'):
        ('tests/safety/test_mutation_kills.py::test_every_wedge_of_an_exam_is_checked_after_a_transfer', 'applied'),
    ("verify._run_verify", "elif i <= n_main + n_tact:"):
        ("tests/safety/test_verify_lifted_finger.py::test_the_first_lifted_finger_part_too_deep_is_an_indentation",
         "applied"),
}

#: Survivors not killed in this session (no test yet), keyed like EQUIVALENT: why, and what a test needs.
OPEN: dict[tuple[str, str], str] = {}

#: Written into the report under "Notes" (what the score does and does not cover).
NOTES = """\
- **Issue 16's two mutations**, each applied alone by hand to a private copy of the staged tree at
  the run's commit (never to the shared tree): the verification jerk check made unable to fail
  (`r <= 1.0 + FD_SLACK or name == "jerk"` in `verify._run_verify`) is killed by
  `tests/safety/test_safety_rules.py::test_verify_jerk_ratio`; the "vertex of a non-finger link
  below the phantom surface" test made unable to fire (`... .max(axis=1) > np.inf`, now in
  `clearance_rules.phantom_rule`) is killed by `tests/safety/test_safety_rules.py::test_link_inside_the_phantom`.
  Both tests run in `make test`.
- **Design, sized by the pilot** (`benchmarks/results/mutation-pilot.txt`, gate.py + task.py, 60
  mutants at load 9: killed 7.7 s, survived 40 s, 15 s per mutant overall): 300 mutants with 2
  workers is ~40 min of mutants plus staging, mutmut's stats and clean runs and the timeout re-runs.
  The pilot's 14 survivors were handled before the run (13 killed by
  `tests/safety/test_mutation_kills.py`, committed before the run, 1 equivalent). The census of
  the rule functions was not run: they hold 3,036 of the 6,270 mutants (~6 h); instead the
  sample's mutants in them are scored apart.
- **Estimates:** each file is a stratum (10 mutants + a share of the rest proportional to its
  size, seeded); per file a 95 % Wilson interval on killed / (sampled - equivalent); over
  `safety/` the stratified estimate (files weighted by their mutant counts) with a Wilson interval
  at the effective sample size p (1 - p) / Var; no finite-population correction (conservative).
  "Now" counts the survivors killed by tests written after the run, each checked by applying the
  mutant by hand to a private copy of the stage (red there, green unmutated).
- **Tests:** every safety test file, less the two 15-20 s property tests (`DESELECT`), which
  every surviving mutant of a function they touch would pay for again; they run under `--fuzz`
  (below). A mutant only they would kill counts as survived (the score is a lower bound).
- **A fork artifact:** mutmut forks each mutant's test run from the process that ran its stats
  run, so a result cached there (`functools.lru_cache`: the sphere model, the fcl robot, ...) is
  inherited and a mutant inside the cached computation never runs. Such survivors were applied by
  hand and run in a fresh process (listed as killed by the existing tests, with that reason).
- **Timeouts are not kills:** mutmut's budget is (the tests' stats-run time + 1 s) x 5 x 2 CPU
  seconds; every timeout and every SIGKILL ("segfault" -9) was re-run with a 6x budget. A mutant
  whose test process died of SIGSEGV (-11, e.g. None handed to fcl) is counted killed.
- **String mutations are not generated** (messages, details); arithmetic inside f-strings is,
  and those survivors were killed by tests that read the detail a user sees.
"""


def sh(cmd: list[str], cwd: Path, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, check=check, text=True, capture_output=True)


def commit_of_head() -> str:
    return sh(["git", "rev-parse", "--short", "HEAD"], ROOT).stdout.strip()


def mutmut_bin() -> str:
    return str(Path(sys.executable).with_name("mutmut"))


def _toml_list(xs) -> str:
    return "[" + ", ".join(f'"{x}"' for x in xs) + "]"


def stage(stage_dir: Path, files: list[str], tests: list[str], disable: list[str]) -> list[str]:
    """The committed tree at HEAD in the installed layout, with the mutmut section; the test files."""
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True)
    tar = subprocess.run(["git", "archive", "--format=tar", "HEAD"], cwd=ROOT, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(stage_dir, filter="data")
    for name in ("safety", "export", "zoo"):
        if (stage_dir / name).is_dir():
            shutil.move(str(stage_dir / name), str(stage_dir / "deepmp_edge" / name))
    missing = [f for f in files if not (stage_dir / "deepmp_edge" / "safety" / f).is_file()]
    if missing:
        raise SystemExit(f"not in safety/ at HEAD: {missing}")
    test_files = sorted({str(p.relative_to(stage_dir)) for t in tests for p in stage_dir.glob(t) if p.is_file()})
    if not test_files:
        raise SystemExit(f"no test files match {tests}")
    deselect = [x for d in DESELECT if (stage_dir / d.split("::")[0]).is_file() for x in ("--deselect", d)]
    section = "\n".join([
        "", "[tool.mutmut]",
        'source_paths = ["deepmp_edge/"]',
        f"only_mutate = {_toml_list('deepmp_edge/safety/' + f for f in files)}",
        f"pytest_add_cli_args_test_selection = {_toml_list(test_files)}",
        f"pytest_add_cli_args = {_toml_list(['-p', 'no:cacheprovider', '-q', *deselect])}",
        f"timeout_multiplier = {TIMEOUT_MULTIPLIER}",
        f"disable_mutation_types = {_toml_list(disable)}",
        "use_git_change_detection = false",
        "",
    ])
    with open(stage_dir / "pyproject.toml", "a") as fh:
        fh.write(section)
    return test_files


def set_timeout_multiplier(stage_dir: Path, value: float) -> None:
    p = stage_dir / "pyproject.toml"
    p.write_text(re.sub(r"(?m)^timeout_multiplier = .*$", f"timeout_multiplier = {value}", p.read_text()))


#: Generates the mutants the way ``mutmut run`` starts (run in the stage), without running any.
_GENERATE = """
import os
from mutmut.__main__ import (copy_also_copy_files, copy_src_dir, create_mutants, set_mutant_under_test,
                             setup_source_paths, store_lines_covered_by_tests)
from mutmut.configuration import config, get_mutants_dir
set_mutant_under_test("mutant_generation")
config()
os.makedirs(get_mutants_dir(), exist_ok=True)
copy_src_dir(); copy_also_copy_files(); setup_source_paths(); store_lines_covered_by_tests()
print(create_mutants(2))
"""


def generate(stage_dir: Path, nice: int) -> None:
    subprocess.run(["nice", "-n", str(nice), sys.executable, "-c", _GENERATE], cwd=stage_dir, check=True,
                   capture_output=True, text=True)


def metas(stage_dir: Path) -> dict[str, dict]:
    """Every mutant of the mutated files: {name: {"file", "exit", "seconds"}} from mutmut's .meta files."""
    out = {}
    for p in sorted((stage_dir / "mutants" / "deepmp_edge" / "safety").glob("*.py.meta")):
        meta = json.loads(p.read_text())
        for name, code in meta["exit_code_by_key"].items():
            out[name] = {"file": p.name[:-5], "exit": code, "seconds": meta["durations_by_key"].get(name)}
    return out


def function_of(name: str) -> str:
    """``deepmp_edge.safety.verify.x_verify_plan__mutmut_12`` -> ``verify.verify_plan``."""
    mod, _, rest = name[len(PKG):].partition(".")
    rest = rest.rsplit("__mutmut_", 1)[0]
    rest = rest[2:] if rest.startswith("x_") else rest[2:].replace("ǁ", ".") if rest.startswith("xǁ") else rest
    return f"{mod}.{rest}"


def _file_of(name: str) -> str:
    return name[len(PKG):].split(".", 1)[0] + ".py"


def allocate(population: dict[str, int], sample: int, minimum: int) -> dict[str, int]:
    """Sample size per stratum: proportional to its size (largest remainder), at least ``minimum``
    (or the whole stratum), the total ``sample`` unless the minimums exceed it."""
    total = sum(population.values())
    if sample >= total:
        return dict(population)
    take = {f: min(n, minimum) for f, n in population.items()}
    rest = sample - sum(take.values())
    while rest > 0:
        room = {f: population[f] - take[f] for f in population if population[f] > take[f]}
        if not room:
            break
        tot = sum(population[f] for f in room)
        want = {f: rest * population[f] / tot for f in room}
        add = {f: min(room[f], int(want[f])) for f in room}
        left = rest - sum(add.values())
        for f in sorted(room, key=lambda f: want[f] - int(want[f]), reverse=True):
            if left <= 0:
                break
            if add[f] < room[f]:
                add[f] += 1
                left -= 1
        if not any(add.values()):
            break
        for f in add:
            take[f] += add[f]
        rest = sample - sum(take.values())
    return take


def choose(all_names: dict[str, dict], files: list[str], sample: int, minimum: int, seed: int,
           census: list[str]) -> tuple[list[str], list[str]]:
    """(the seeded stratified sample, the census) of mutant names."""
    by_file: dict[str, list[str]] = defaultdict(list)
    for n, m in all_names.items():
        if m["file"] in files:
            by_file[m["file"]].append(n)
    take = allocate({f: len(v) for f, v in by_file.items()}, sample, minimum)
    rng = random.Random(seed)
    chosen = [n for f in sorted(by_file) for n in rng.sample(sorted(by_file[f]), take[f])]
    cen = sorted(n for n in all_names if any(fnmatch.fnmatchcase(function_of(n), c) for c in census))
    return chosen, cen


#: Outcomes that are re-run with a larger budget (never counted as kills): mutmut's budget is CPU
#: time scaled from the stats run, SIGKILL after it reads as "segfault".
RETRY = ("timeout", "segfault", "suspicious", "not checked", "check was interrupted by user")


def run_mutmut(stage_dir: Path, names: list[str], jobs: int, nice: int, log_name: str) -> float:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    t0 = time.time()
    with open(stage_dir.parent / log_name, "a") as log:
        log.write(f"\n# {dt.datetime.now(dt.timezone.utc):%H:%M:%S} UTC: {len(names)} mutants\n")
        log.flush()
        subprocess.run(["nice", "-n", str(nice), mutmut_bin(), "run", "--max-children", str(jobs), *names],
                       cwd=stage_dir, env=env, stdout=log, stderr=subprocess.STDOUT, check=False)
    return time.time() - t0


#: A mutant whose tests died with SIGSEGV (exit -11, e.g. None handed to fcl) is killed: the test
#: run fails. mutmut files it as "segfault" together with SIGKILL (-9), which is what its
#: timeout sends and is not a kill.
SIGSEGV = -11


def status_of(code) -> str:
    from mutmut.stats import status_by_exit_code

    return "killed" if code == SIGSEGV else status_by_exit_code[code]


def wilson(k: float, n: float, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n (n may be an effective, non-integer size)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def stratified(strata: dict[str, tuple[int, int, int]]) -> tuple[float, float, float, float]:
    """Overall score from per-stratum (population, scored, killed): the stratified estimate
    sum_h W_h p_h (W_h: the stratum's share of the population's non-equivalent mutants, estimated
    from its sample) and a Wilson interval at the effective sample size p (1 - p) / Var."""
    w = {h: N * 1.0 for h, (N, n, k) in strata.items() if n > 0}
    tot = sum(w.values())
    p = sum(w[h] / tot * strata[h][2] / strata[h][1] for h in w)
    var = sum((w[h] / tot) ** 2 * (k / n) * (1 - k / n) / n for h, (N, n, k) in strata.items() if n > 0)
    n_all = sum(n for (N, n, k) in strata.values())
    n_eff = p * (1 - p) / var if var > 0 else n_all
    lo, hi = wilson(p * n_eff, n_eff)
    return p, lo, hi, n_eff


def _mutated_line(diff: str) -> str:
    plus = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    return plus[0] if plus else ""


def diff_of(stage_dir: Path, name: str) -> str:
    for _ in range(3):  # `mutmut show` fails while a running mutmut rewrites the file's .meta
        out = sh([mutmut_bin(), "show", name], stage_dir, check=False).stdout
        if out.strip():
            return out
        time.sleep(1)
    return out


def fate(name: str, diff: str) -> tuple[str, str]:
    """("equivalent" | "killed after" | "open", text) of a surviving mutant."""
    line = _mutated_line(diff)
    for key in ((function_of(name), line), (_file_of(name), line)):
        if key in EQUIVALENT:
            return "equivalent", f"Equivalent: {EQUIVALENT[key]}"
        if key in KILLED_AFTER:
            t, how = KILLED_AFTER[key]
            return "killed after", f"Killed after the run by `{t}` ({how})"
    for key in ((function_of(name), line), (_file_of(name), line)):
        if key in OPEN:
            return "open", f"Open (not killed in this session): {OPEN[key]}"
    return "open", "Not classified: a test should kill it."


def timing(results: dict[str, dict]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = defaultdict(list)
    for m in results.values():
        if m["seconds"] is not None:
            out[status_of(m["exit"])].append(m["seconds"])
    return out


def _q(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def timing_lines(results: dict[str, dict]) -> list[str]:
    rows = ["| outcome | mutants | mean s | median s | p90 s | max s |", "|---|---:|---:|---:|---:|---:|"]
    for st, xs in sorted(timing(results).items()):
        rows.append(f"| {st} | {len(xs)} | {sum(xs) / len(xs):.1f} | {_q(xs, 0.5):.1f} | {_q(xs, 0.9):.1f} | {max(xs):.1f} |")
    return rows


def run_design(stage_dir: Path, a, log_name: str) -> dict:
    """Stage, generate, choose, run, re-run the timeouts; the run's record (also saved as JSON)."""
    commit = commit_of_head()
    t_start = time.time()
    started = f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    tests = stage(stage_dir, a.files, a.tests, a.disable)
    generate(stage_dir, a.nice)
    t_gen = time.time() - t_start
    allm = metas(stage_dir)
    chosen, cen = choose(allm, a.files, a.sample, a.min_per_file, a.seed, a.census)
    names = sorted(set(chosen) | set(cen))
    rec = {"commit": commit, "started": started, "files": a.files,
           "tests": tests, "deselect": list(DESELECT), "disable": a.disable, "sample": chosen, "census": cen,
           "census_globs": a.census, "seed": a.seed, "sample_size": a.sample, "min_per_file": a.min_per_file,
           "jobs": a.jobs, "population": dict(Counter(m["file"] for m in allm.values())), "generate_s": t_gen}
    (stage_dir.parent / f"{stage_dir.name}-run.json").write_text(json.dumps(rec, indent=1))
    rec["run_s"] = run_mutmut(stage_dir, names, a.jobs, a.nice, log_name)
    retry = [n for n, m in metas(stage_dir).items() if n in set(names) and status_of(m["exit"]) in RETRY]
    rec["retried"] = retry
    rec["retry_s"] = 0.0
    if retry:
        set_timeout_multiplier(stage_dir, TIMEOUT_MULTIPLIER * RETRY_MULTIPLIER)
        rec["retry_s"] = run_mutmut(stage_dir, retry, a.jobs, a.nice, log_name)
        set_timeout_multiplier(stage_dir, TIMEOUT_MULTIPLIER)
    rec["wall_s"] = time.time() - t_start
    rec["finished"] = f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    (stage_dir.parent / f"{stage_dir.name}-run.json").write_text(json.dumps(rec, indent=1))
    return rec


def write_pilot(stage_dir: Path, rec: dict, target: Path = PILOT) -> None:
    res = {n: m for n, m in metas(stage_dir).items() if n in set(rec["sample"]) | set(rec["census"])}
    counts = Counter(status_of(m["exit"]) for m in res.values())
    t = timing(res)
    lines = [f"# Pilot of benchmarks/mutation.py ({rec['started']} - {rec['finished']}, commit {rec['commit']})", "",
             f"files {', '.join(rec['files'])}; {len(res)} mutants (seed {rec['seed']}), {rec['jobs']} workers, nice; "
             f"load average at the end {os.getloadavg()[0]:.1f}",
             f"wall: stage + generate {rec['generate_s']:.0f} s, mutmut run {rec['run_s']:.0f} s (incl. stats + clean run), "
             f"timeouts re-run {rec['retry_s']:.0f} s ({len(rec['retried'])} mutants)",
             "outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())), "",
             "seconds per mutant (wall, one worker):", *timing_lines(res), ""]
    for n in sorted(x for x, m in res.items() if status_of(m["exit"]) != "killed"):
        d = diff_of(stage_dir, n)
        lines.append(f"survivor {n}: {_mutated_line(d)}\n    -> {fate(n, d)[1]}")
    lines.append("")
    mean = {k: sum(v) / len(v) for k, v in t.items()}
    per = sum(sum(v) for v in t.values()) / max(1, sum(len(v) for v in t.values()))
    lines.append(f"mean over all outcomes: {per:.2f} s per mutant -> {2 * 3600 / per:.0f} mutants per hour on 2 workers "
                 f"(minus the stats and clean runs)")
    lines += [f"mean {k}: {v:.2f} s" for k, v in sorted(mean.items())]
    target.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


FUZZ_OUT = OUT / "fuzz-output.txt"


def run_fuzz() -> None:
    """Run the property-based tests with hypothesis statistics (working tree), output kept."""
    res = subprocess.run(["nice", "-n", "10", sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                          "--hypothesis-show-statistics", *FUZZ_TESTS], cwd=ROOT, text=True, capture_output=True)
    FUZZ_OUT.parent.mkdir(parents=True, exist_ok=True)
    FUZZ_OUT.write_text(f"# {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit_of_head()} "
                        f"(working tree), exit {res.returncode}\n" + res.stdout + res.stderr)


def fuzz_counts() -> list[tuple[str, str, str]]:
    """(test, hypothesis cases, note) of each property-based test, from the last ``run_fuzz``."""
    if not FUZZ_OUT.exists():
        return []
    text = FUZZ_OUT.read_text()
    rows, test = [], None
    for line in text.splitlines():
        m = re.match(r"^(tests/\S+::\S+):", line.strip())
        if m:
            test = m.group(1)
        m = re.search(r"(\d+) passing, (\d+) failing, and (\d+) invalid", line)
        if m and test:
            rows.append((test, f"{m.group(1)} passing, {m.group(2)} failing, {m.group(3)} invalid", "generate phase"))
        m = re.search(r"gate fuzz: (\d+) cases, (.*)$", line)  # a @given inside the test: its own count
        if m:
            rows.append(("tests/safety/test_gate_property.py::test_the_gate_never_accepts_an_unsafe_mutant",
                         f"{m.group(1)} cases, none accepted unsafe", m.group(2).replace("|", "/")))
    summary = [ln for ln in text.splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    rows.append(("(pytest summary)", summary[-1].strip("= ") if summary else "?", text.splitlines()[0].lstrip("# ")))
    return rows


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def write(stage_dir: Path, rec: dict, fuzz: list) -> None:
    allm = metas(stage_dir)
    chosen = set(rec["sample"]) | set(rec["census"])
    everything = {n: status_of(allm[n]["exit"]) for n in chosen if n in allm}
    not_run = {n for n, st in everything.items() if st == "not checked"}
    undecided = {n for n, st in everything.items() if st in ("timeout", "segfault", "suspicious")}
    undecided |= not_run & set(rec.get("retried", []))  # timed out, and the re-run was stopped before them
    not_run -= undecided
    sample = set(rec["sample"]) - not_run - undecided  # the scored mutants
    census = set(rec["census"]) - not_run - undecided
    ran = {n: allm[n] for n in sample | census}
    status = {n: everything[n] for n in ran}
    survivors = sorted(n for n, s in status.items() if s != "killed")
    diffs = {n: diff_of(stage_dir, n) for n in survivors}
    fates = {n: fate(n, diffs[n]) for n in survivors}
    counts = Counter(status.values())
    mver = sh([sys.executable, "-c", "import mutmut; print(mutmut.__version__)"], ROOT, check=False).stdout.strip()

    def tally(names):
        """(ran, killed, equivalent, killed after, open) of a set of mutant names."""
        k = sum(status[n] == "killed" for n in names)
        e = sum(fates[n][0] == "equivalent" for n in names if n in fates)
        la = sum(fates[n][0] == "killed after" for n in names if n in fates)
        return len(names), k, e, la, len(names) - k - e - la

    pop = rec["population"]
    lines = [
        "# Mutation testing of the safety stage (issue 16)", "",
        f"Generated by `benchmarks/mutation.py` (`make mutation`), run {rec['started']} - {rec['finished']}, commit "
        f"`{rec['commit']}` (the committed tree; work in progress is not scored), mutmut {mver}, {rec['jobs']} workers "
        f"under nice on the shared 2-core machine: {rec['wall_s'] / 60:.0f} min wall (stage + generate "
        f"{rec['generate_s'] / 60:.1f} min, mutmut incl. its stats and clean runs {rec['run_s'] / 60:.0f} min, "
        f"{len(rec['retried'])} timeouts re-run with a {RETRY_MULTIPLIER:g}x budget {rec['retry_s'] / 60:.0f} min).", "",
        f"**Scope:** all {sum(pop.values())} mutants of the {len(rec['files'])} rule files of `safety/` "
        f"({', '.join(f'`{f}`' for f in rec['files'])}); mutation types not generated: "
        f"{', '.join(rec['disable']) or 'none'}. **Tests:** {', '.join(f'`{t}`' for t in rec['tests'])}, each "
        f"mutant running the ones that executed its function (fastest first, stop at the first failure), less "
        f"{', '.join(f'`{t}`' for t in rec['deselect'])} (long property tests, run by `--fuzz` below).", "",
        f"**Design:** a stratified random sample (seed {rec['seed']}) of {len(rec['sample'])} mutants, every file a "
        f"stratum ({rec['min_per_file']} mutants + a share of the rest proportional to its mutant count), estimating the score per file "
        f"and over `safety/`; plus the census of the rule functions ({len(census)} mutants: "
        f"{', '.join(f'`{c}`' for c in rec['census_globs']) or 'none'}), scored exactly. Sized by the pilot in "
        "`benchmarks/results/mutation-pilot.txt`. Score = killed / (mutants - equivalent); timeouts are not kills.", "",
        "Outcomes of the run: " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(everything.values()).items()))
        + f". Scored: {len(sample)} of the {len(rec['sample'])} sampled mutants; not scored: {len(not_run)} not run "
        f"(the run was stopped: {rec.get('stopped', 'it was not')}) and {len(undecided)} undecided (out of time"
        f"{' again after the re-run' if rec['retried'] else ', not re-run'}), each listed per file below.", "",
    ]
    for label, use_after in (("at the recorded run", False), ("with the tests added after the run", True)):
        strata = {}
        for f in rec["files"]:
            ns = [n for n in sample if _file_of(n) == f]
            r, k, e, la, _ = tally(ns)
            strata[f] = (pop.get(f, 0), r - e, k + (la if use_after else 0))
        p, lo, hi, neff = stratified(strata)
        lines.append(f"**Estimated score over `safety/` {label}:** **{_pct(p)}** (95 % CI {_pct(lo)} - {_pct(hi)}, "
                     f"stratified estimate, Wilson interval at the effective sample size {neff:.0f}).")
        lines.append("")
    if not_run or undecided:
        r, k, e, la, _ = tally(sorted(sample))
        tot = len(rec["sample"]) - e
        lo, hi = wilson(k + la, tot)
        lines += [f"**Worst case** (every one of the {len(not_run)} not-run and {len(undecided)} undecided mutants "
                  f"counted a survivor; files pooled): {k + la} / {tot} = {_pct((k + la) / tot)} [{_pct(lo)}, {_pct(hi)}] "
                  "now. Files with no scored mutant drop out of the stratified estimate above (it assumes they "
                  "score like the rest).", ""]
    rules = [n for n in sample if any(fnmatch.fnmatchcase(function_of(n), g) for g in RULE_FUNCTIONS)]
    r, k, e, la, op = tally(rules)
    if r > e:
        lo, hi = wilson(k, r - e)
        lo2, hi2 = wilson(k + la, r - e)
        lines += [f"**The rule functions** (the sample's {r} mutants in the functions that carry issue 16's rules, "
                  f"{', '.join(f'`{g}`' for g in RULE_FUNCTIONS)}): {k} killed, {e} equivalent, {la} killed by tests "
                  f"added after the run, {op} open: {_pct(k / (r - e))} [{_pct(lo)}, {_pct(hi)}] at the run, "
                  f"**{_pct((k + la) / (r - e))}** [{_pct(lo2)}, {_pct(hi2)}] now (pooled Wilson intervals).", ""]
    lines += ["| file | mutants | sampled | not run | undecided | scored | killed | equivalent | killed after | open | "
              "score at the run [95 % CI] | score now [95 % CI] |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for f in rec["files"]:
        ns = [n for n in sample if _file_of(n) == f]
        n_s = sum(_file_of(n) == f for n in rec["sample"])
        n_nr, n_ud = sum(_file_of(n) == f for n in not_run), sum(_file_of(n) == f for n in undecided)
        r, k, e, la, op = tally(ns)
        cells = []
        for kk in (k, k + la):
            lo, hi = wilson(kk, r - e)
            cells.append(f"{_pct(kk / (r - e))} [{_pct(lo)}, {_pct(hi)}]" if r > e else "-")
        lines.append(f"| {f} | {pop.get(f, 0)} | {n_s} | {n_nr} | {n_ud} | {r} | {k} | {e} | {la} | {op} | {cells[0]} | "
                     f"{cells[1]} |")
    if census:
        lines += ["", "## Census of the rule functions (every mutant)", "",
                  "| function | mutants | killed | equivalent | killed after | open | score at the run | score now |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        tot = [0, 0, 0, 0, 0]
        for fn in sorted({function_of(n) for n in census}):
            r, k, e, la, op = tally([n for n in census if function_of(n) == fn])
            tot = [a + b for a, b in zip(tot, (r, k, e, la, op))]
            lines.append(f"| `{fn}` | {r} | {k} | {e} | {la} | {op} | {_pct(k / (r - e)) if r > e else '-'} | "
                         f"{_pct((k + la) / (r - e)) if r > e else '-'} |")
        r, k, e, la, op = tot
        lines.append(f"| **all** | {r} | {k} | {e} | {la} | {op} | **{_pct(k / (r - e))}** | **{_pct((k + la) / (r - e))}** |")
    lines += ["", "## Time per mutant (wall seconds, one worker)", "", *timing_lines(ran), "", "## Notes", "", NOTES,
              "## Surviving mutants", ""]
    if not survivors:
        lines.append("None.")
    for n in survivors:
        where = " + ".join(x for x, s in (("sample", sample), ("census", census)) if n in s)
        lines += [f"### `{n}` ({status[n]}; {where})", "", fates[n][1], "", "```diff", diffs[n].strip(), "```", ""]
    for title, group in (("Undecided (out of time after the re-run; not scored)", undecided),
                         ("Not run (the run was stopped; not scored)", not_run)):
        if group:
            lines += [f"## {title}", "", ", ".join(f"`{n[len(PKG):]}`" for n in sorted(group)), ""]
    if fuzz:
        lines += ["## Property-based fuzz (hypothesis)", "", "| test | cases | note |", "|---|---|---|"]
        lines += [f"| `{a}` | {b} | {c} |" for a, b, c in fuzz]
        lines.append("")
    RESULT.write_text("\n".join(lines) + "\n")
    SAMPLE_LIST.write_text(f"# the mutants of the run of {rec['started']} (commit {rec['commit']}, seed {rec['seed']}): "
                           "name, outcome\n" + "".join(f"{n} {everything[n]}\n" for n in sorted(everything)))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", nargs="+", default=list(DEFAULT_FILES), help="files of safety/ to mutate (strata)")
    ap.add_argument("--tests", nargs="+", default=list(DEFAULT_TESTS), help="test files (globs)")
    ap.add_argument("--sample", type=int, default=SAMPLE, help="size of the stratified random sample")
    ap.add_argument("--min-per-file", type=int, default=MIN_PER_FILE)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--census", nargs="*", default=list(CENSUS), help="function globs run in full, e.g. 'gate.looser_fields'")
    ap.add_argument("--disable", nargs="*", default=list(DISABLED_TYPES), help="mutmut mutation types not generated")
    ap.add_argument("--jobs", type=int, default=2, help="mutmut workers (at most 2 on the shared machine)")
    ap.add_argument("--nice", type=int, default=10, help="niceness of mutmut (the shared machine's rule: 10)")
    ap.add_argument("--pilot", action="store_true",
                    help="time the outcomes in out/mutation/pilot and write benchmarks/results/mutation-pilot.txt")
    ap.add_argument("--stage", default=None, help="stage folder under out/mutation (default: stage, or pilot)")
    ap.add_argument("--fuzz", action="store_true", help="also run the property tests and record their case counts")
    ap.add_argument("--fuzz-only", action="store_true", help="only run the property tests (output kept for the report)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from the last run's stage")
    a = ap.parse_args(argv)
    if a.fuzz_only:
        run_fuzz()
        print(FUZZ_OUT.read_text()[-2000:])
        return
    stage_dir = OUT / (a.stage or ("pilot" if a.pilot else STAGE.name))
    if a.report_only:
        rec = json.loads((stage_dir.parent / f"{stage_dir.name}-run.json").read_text())
    else:
        rec = run_design(stage_dir, a, f"{stage_dir.name}-mutmut.log")
    if a.pilot:
        write_pilot(stage_dir, rec, PILOT if stage_dir.name == "pilot" else OUT / f"{stage_dir.name}-timing.txt")
        return
    if a.fuzz:
        run_fuzz()
    write(stage_dir, rec, fuzz_counts())
    print(RESULT.read_text().split("## Notes")[0])


if __name__ == "__main__":
    main()
