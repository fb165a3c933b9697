"""``deepmp-edge verify-plan``: exit codes and output."""

from __future__ import annotations

import json

import numpy as np
import pytest
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach
from typer.testing import CliRunner

from deepmp_edge.core import promp
from deepmp_edge.cli import EXIT_BAD_INPUT, EXIT_REFUSED, app
from deepmp_edge.core.robot import HOME
from deepmp_edge.safety import SafetyConfig, Scene, make_safe, write_plan


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    v, f = dome_mesh()
    plan = make_safe(reach(contact_pose(0.002)), HOME, Scene(0.0, v, f), "rtp", SafetyConfig(),
                     promp.ProMPConfig.for_task("rtp"))
    path = tmp_path_factory.mktemp("plans") / "plan.json"
    write_plan(path, plan, {"model": "test"})
    return path


def test_verify_plan_accepts_a_safe_plan(plan_file):
    res = CliRunner().invoke(app, ["verify-plan", str(plan_file), "--table-only", "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert rep["passed"] and any(c["name"] == "verify.jerk_ratio" for c in rep["checks"])


def test_verify_plan_refuses_a_tampered_plan_with_exit_3(plan_file, tmp_path):
    d = json.loads(plan_file.read_text())
    for p in d["trajectory"]["points"][1000:1100]:
        p["positions"][0] += 0.01
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    res = CliRunner().invoke(app, ["verify-plan", str(bad), "--table-only"])
    assert res.exit_code == EXIT_REFUSED
    assert "velocity_ratio" in res.output


def test_verify_plan_rejects_missing_and_malformed_files(plan_file, tmp_path):
    res = CliRunner().invoke(app, ["verify-plan", str(tmp_path / "none.json"), "--table-only"])
    assert res.exit_code == EXIT_BAD_INPUT and "not found" in res.output
    (tmp_path / "x.json").write_text(json.dumps({"joint_names": []}))
    res = CliRunner().invoke(app, ["verify-plan", str(tmp_path / "x.json"), "--table-only"])
    assert res.exit_code == EXIT_BAD_INPUT and "x.json" in res.output
    np.save(tmp_path / "d.npy", np.zeros((4, 4), np.float32))
    res = CliRunner().invoke(app, ["verify-plan", str(plan_file), "--depth", str(tmp_path / "d.npy")])
    assert res.exit_code == EXIT_BAD_INPUT and "depth" in res.output
