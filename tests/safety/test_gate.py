"""``verify-plan`` as the last gate (issue 13, V1-V4): each case asserts the exit code and one line.

The scene is a rendered phantom frame; the plans are made by the real safety stage, one under
the default config (2 mm press at the nipple) and one under a relaxed config (19 mm press).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge.cli import app
from deepmp_edge.core import promp
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.robot import HOME, inverse_kinematics
from deepmp_edge.safety import SafetyConfig, make_safe, scene_from_depth, write_plan
from deepmp_edge.sim.dome import reach

runner = CliRunner()
RELAXED = dict(indentation_limit=0.03, clearance_phantom_tool=0.001, clearance_phantom=0.01)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    folder = tmp_path_factory.mktemp("gate")
    ph = Phantom(0.43, -0.03, 0.3)
    _, depth = render_scene(ph, np.random.default_rng(3))
    scene = scene_from_depth(depth, D435I, camera_extrinsics())
    out = {"dir": folder}
    for name, press, cfg in (("ok", 0.002, SafetyConfig()), ("deep", 0.019, SafetyConfig().with_(**RELAXED))):
        q = inverse_kinematics(ph.nipple - np.array([0, 0, press]), axis=np.array([0, 0, -1.0]), q0=HOME)
        plan = make_safe(reach(q), HOME, scene, "rtp", cfg, promp.ProMPConfig.for_task("rtp"))
        write_plan(folder / f"{name}.json", plan, {"model": "test"})
        out[name] = folder / f"{name}.json"
    np.save(folder / "depth_m.npy", depth)
    np.save(folder / "depth_mm.npy", np.round(depth * 1000).astype(np.uint16))
    nan = depth.copy()
    nan[depth == 0] = np.nan  # REP 118 float depth
    np.save(folder / "depth_nan.npy", nan)
    return out


def gate(*args):
    res = runner.invoke(app, ["verify-plan", *map(str, args)])
    return res, res.stderr.strip().splitlines()


def edited(world, tmp_path, name, fn):
    d = json.loads(world[name].read_text())
    fn(d)
    p = tmp_path / f"{name}-edited.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("depth", ["depth_m.npy", "depth_mm.npy", "depth_nan.npy"])
def test_a_safe_plan_passes_with_every_depth_convention(world, depth):
    res, lines = gate(world["ok"], "--depth", world["dir"] / depth)
    assert res.exit_code == 0, res.output
    assert "verify.contact.depth" in res.stdout and lines == []


def test_v1_a_plan_made_under_a_relaxed_config_is_refused_naming_the_difference(world):
    res, lines = gate(world["deep"], "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and len(lines) == 1, res.output
    assert lines[0].startswith("refused: gate:") and "indentation_limit 0.03 > 0.008" in lines[0]
    assert "FAIL verify.contact.depth" in res.stdout  # and it is too deep in the default config's eyes


def test_v1_a_relaxed_config_relabelled_as_the_default_is_still_too_deep(world, tmp_path):
    p = edited(world, tmp_path, "deep", lambda d: d["metadata"]["safety_report"].update(config=SafetyConfig().to_dict()))
    res, lines = gate(p, "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and len(lines) == 1 and "recorded_config" not in lines[0], res.output
    assert "indentation" in lines[0] or "contact.depth" in lines[0]


def test_v1_an_explicit_config_is_the_one_judged_by(world, tmp_path):
    cfg = tmp_path / "relaxed.json"
    cfg.write_text(json.dumps(RELAXED))
    res, lines = gate(world["deep"], "--depth", world["dir"] / "depth_m.npy", "--config", cfg)
    assert res.exit_code == 0, res.output
    assert "ok   gate.recorded_config" in res.stdout


def test_v2_uint16_millimetre_depth_is_converted_and_finds_the_phantom(world):
    res, lines = gate(world["deep"], "--depth", world["dir"] / "depth_mm.npy", "--config", world["dir"] / "none.json")
    assert res.exit_code == 2 and "not found" in lines[0]  # a missing --config is bad input, not a default
    res, lines = gate(world["deep"], "--depth", world["dir"] / "depth_mm.npy")
    assert res.exit_code == 3 and "FAIL verify.contact.depth" in res.stdout


def test_v2_without_depth_the_gate_needs_table_only_and_says_what_it_did_not_check(world):
    res, lines = gate(world["ok"])
    assert res.exit_code == 2 and len(lines) == 1 and "--table-only" in lines[0]
    res, lines = gate(world["ok"], "--table-only")
    assert res.exit_code == 0 and "NOT checked" in res.stdout and "contact.depth" not in res.stdout
    res, lines = gate(world["ok"], "--table-only", "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 2 and len(lines) == 1


@pytest.mark.parametrize("edit, check", [
    (lambda p: p.update(velocities=[0.0] * 7), "velocity_consistency"),
    (lambda p: p.update(velocities=[10 * v for v in p["velocities"]]), "velocity_consistency"),
    (lambda p: p.update(accelerations=[0.0] * 7), "acceleration_consistency"),
    (lambda p: p.update(accelerations=[10 * v for v in p["accelerations"]]), "acceleration_consistency"),
])
def test_v3_written_velocities_and_accelerations_are_checked(world, tmp_path, edit, check):
    def fn(d):
        for p in d["trajectory"]["points"]:
            edit(p)

    res, lines = gate(edited(world, tmp_path, "ok", fn), "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and len(lines) == 1 and check in lines[0], res.output


def test_v3_x10_written_velocities_also_break_the_limit(world, tmp_path):
    def fn(d):
        for p in d["trajectory"]["points"]:
            p["velocities"] = [10 * v for v in p["velocities"]]

    res, _ = gate(edited(world, tmp_path, "ok", fn), "--table-only")
    assert "FAIL gate.written_velocity_ratio" in res.stdout


@pytest.mark.parametrize("bound, value, check", [
    ("max_plan_bytes", 100_000, "gate.file_bytes"),
    ("max_plan_points", 1000, "gate.points"),
    ("max_duration", 1.0, "gate.duration"),
])
def test_v4_size_points_and_duration_are_bounded_before_verification(world, tmp_path, monkeypatch, bound, value, check):
    from deepmp_edge.safety import gate as gate_module

    monkeypatch.setattr(gate_module, "verify_plan", lambda *a, **k: pytest.fail("verified a file over the bound"))
    if bound == "max_plan_bytes":  # refused on its size alone: the file is never parsed
        monkeypatch.setattr(gate_module, "read_plan", lambda *a, **k: pytest.fail("read a file over the size bound"))
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({bound: value}))
    res, lines = gate(world["ok"], "--table-only", "--config", cfg)
    assert res.exit_code == 3 and len(lines) == 1 and check in lines[0], res.output


def test_v4_default_bounds_refuse_the_fuzzed_million_point_file():
    cfg = SafetyConfig.load()
    assert cfg.max_plan_points < 1_000_000 and cfg.max_plan_bytes < 326e6


def test_the_measured_start_state_must_match(world):
    far = ",".join(str(v + 0.01) for v in HOME)
    res, lines = gate(world["ok"], "--table-only", "--start", far)
    assert res.exit_code == 3 and "measured_start" in lines[0]
    res, _ = gate(world["ok"], "--table-only", "--start", ",".join(map(str, HOME)))
    assert res.exit_code == 0


def test_a_declared_task_is_checked_and_a_failed_task_rule_refuses(world, tmp_path):
    from deepmp_edge.safety.gate import gate_plan_file

    p = edited(world, tmp_path, "ok", lambda d: d["metadata"].update(task="rtp"))
    scene = scene_from_depth(np.load(world["dir"] / "depth_m.npy"), D435I, camera_extrinsics())
    calls = []

    def missed(meta, arr, scn):
        calls.append(meta["task"])
        return [("task.rtp.goal_distance", 0.05, 0.01, False, "final contact to the goal, m")]

    res = gate_plan_file(p, scene, SafetyConfig(), task_check=missed)
    assert calls == ["rtp"] and not res.passed and res.report.reason.startswith("gate: task.rtp.goal_distance")
    res = gate_plan_file(p, None, SafetyConfig(), task_check=missed)  # table only: cannot be checked, and says so
    assert len(calls) == 1 and any("task rules NOT checked" in n for n in res.notes)
    res = gate_plan_file(world["ok"], scene, SafetyConfig(), task_check=missed)  # no task declared
    assert res.passed and len(calls) == 1


def test_a_declared_task_without_its_goal_is_refused_by_the_task_rules(world, tmp_path):
    pytest.importorskip("deepmp_edge.safety.task")
    p = edited(world, tmp_path, "ok", lambda d: d["metadata"].update(task="rtp"))
    res, lines = gate(p, "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and len(lines) == 1 and "task" in lines[0], res.output


def test_verify_plan_reads_a_rosbag2_plan_like_the_json_file(world, tmp_path):
    pytest.importorskip("rosbags")
    from deepmp_edge.safety.plan_bag import write_plan_bag

    ok = write_plan_bag(tmp_path / "ok.bag", json.loads(world["ok"].read_text()))
    res, lines = gate(ok, "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 0 and "verify.contact.depth" in res.stdout, res.output
    deep = write_plan_bag(tmp_path / "deep.bag", json.loads(world["deep"].read_text()))
    res, lines = gate(deep, "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and "indentation_limit 0.03 > 0.008" in lines[0]


def test_every_config_field_is_classified_for_the_looseness_rule():
    from dataclasses import fields

    from deepmp_edge.safety.gate import LOOSER_IF_LARGER, LOOSER_IF_SMALLER, NEUTRAL

    lists = list(LOOSER_IF_LARGER) + list(LOOSER_IF_SMALLER) + list(NEUTRAL)
    assert sorted(lists) == sorted(f.name for f in fields(SafetyConfig)), "a SafetyConfig field needs a direction"


def test_a_file_recording_its_own_refusal_is_refused(world, tmp_path):
    p = edited(world, tmp_path, "ok", lambda d: d["metadata"]["safety_report"].update(passed=False))
    res, lines = gate(p, "--depth", world["dir"] / "depth_m.npy")
    assert res.exit_code == 3 and "recorded_verdict" in lines[0]
