"""The offline 3-D page of a plan: what it contains, that it fetches nothing, and that a browser
draws it (headless Chromium; that test is skipped where no Chromium is installed).

The plan is a minimum-jerk reach from HOME onto a rendered phantom's frame, written through the
plan-file format itself, so the page reads a real plan file.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge import safety
from deepmp_edge.cli import app
from deepmp_edge.core.robot import HOME, forward_kinematics
from deepmp_edge.planning.view import MAX_FRAMES, link_poses, robot_meshes, view_data
from deepmp_edge.sim.dome import contact_pose

runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A plan file (3 s reach at 1 kHz, RTP goal) and a rendered depth frame."""
    from deepmp_edge.safety.config import SafetyConfig
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    folder = tmp_path_factory.mktemp("view")
    q1 = contact_pose(press=0.002)
    t = np.arange(3001) / 1000.0
    tau = t / 3.0
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / 3.0
    sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / 9.0
    dq = q1 - HOME
    report = safety.SafetyReport("rtp", SafetyConfig.load().to_dict(), HOME.tolist())
    report.passed = True
    from types import SimpleNamespace

    plan = SimpleNamespace(t=t, q=HOME + s[:, None] * dq, qd=sd[:, None] * dq, qdd=sdd[:, None] * dq, report=report)
    goal = forward_kinematics(q1)[0]
    extra = {"task": "rtp", "model": "test-model", "task_goal": {"task": "rtp", "goal": goal.tolist(), "start": None}}
    path = folder / "plan.json"
    safety.plan_io.write_plan(path, plan, extra)
    _, depth = render_scene(Phantom(0.45, -0.03, 0.3), np.random.default_rng(3))
    np.save(folder / "depth.npy", depth)
    return {"dir": folder, "plan": path, "depth": folder / "depth.npy", "q": plan.q, "goal": goal}


def test_link_meshes_are_posed_where_pinocchio_places_them(files):
    meshes = robot_meshes()
    names = [m["name"] for m in meshes]
    assert {"panda_link0_0", "panda_link7_0", "panda_hand_0"} <= set(names)
    assert all(len(m["vertices"]) >= 8 and m["faces"].max() < len(m["vertices"]) for m in meshes)
    poses = link_poses(files["q"][[0, -1]], names)
    assert poses.shape == (2, len(names), 3, 4)
    np.testing.assert_allclose(poses[0, 0], np.c_[np.eye(3), np.zeros(3)], atol=1e-9)  # the base link does not move
    assert np.linalg.norm(poses[1, -1, :, 3] - poses[0, -1, :, 3]) > 0.05  # the hand does
    for p in poses.reshape(-1, 3, 4):
        np.testing.assert_allclose(p[:, :3] @ p[:, :3].T, np.eye(3), atol=1e-9)


def test_view_data_follows_the_plan(files):
    plan = safety.read_plan(files["plan"])
    d = view_data(plan, np.load(files["depth"]))
    assert len(d["t"]) <= MAX_FRAMES + 1 and d["t"][0] == 0.0 and d["t"][-1] == pytest.approx(3.0)
    assert len(d["poses"]) == len(d["t"]) == len(d["contact"])
    np.testing.assert_allclose(d["contact"][-1], forward_kinematics(files["q"][-1])[0], atol=1e-4)
    np.testing.assert_allclose(d["path"]["p"][0], forward_kinematics(HOME)[0], atol=1e-4)
    assert d["goals"][0]["task"] == "rtp"
    assert d["phantom"] is not None and len(d["phantom"]["v"]) > 100
    assert abs(d["table"]) < 0.01  # the table plane measured from the depth is z = 0
    assert "SAFE" in d["title"]
    assert view_data(plan)["phantom"] is None  # without a depth: robot and path only


def test_cli_view_writes_one_offline_page(files):
    out = files["dir"] / "plan.html"
    res = runner.invoke(app, ["view", str(files["plan"]), "--depth", str(files["depth"]), "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "Plotly.newPlot" in text and 'id="viewdata"' in text
    assert not re.search(r"<script[^>]+src=", text)  # plotly.js is inlined
    import plotly.offline

    assert plotly.offline.get_plotlyjs()[:2000] in text
    ours = re.sub(r"<script>.*?</script>", "", text, count=1, flags=re.S)  # the page less the plotly bundle
    assert "Plotly.newPlot" in ours and not re.search(r"https?://", ours)  # nothing is fetched
    assert runner.invoke(app, ["view", str(files["dir"] / "nope.json"), "--out", str(out)]).exit_code == 2
    assert runner.invoke(app, ["view", str(files["plan"]), "--out", str(files["dir"] / "x.png")]).exit_code == 2


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _screenshot(browser: str, page: str, out, t: float) -> np.ndarray:
    cmd = [browser, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", "--window-size=1200,800", "--virtual-time-budget=8000",
           f"--screenshot={out}", f"file://{page}#t={t}"]
    subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    img = cv2.imread(str(out))
    assert img is not None, f"chromium wrote no screenshot {out}"
    return img[:, :, ::-1]


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="no chromium installed (apt-get install chromium)")
def test_headless_chromium_draws_the_robot_and_the_phantom(files):
    page = files["dir"] / "shot.html"
    assert runner.invoke(app, ["view", str(files["plan"]), "--depth", str(files["depth"]), "--out", str(page)]).exit_code == 0
    start = _screenshot(_chromium(), page, files["dir"] / "start.png", 0.0)
    end = _screenshot(_chromium(), page, files["dir"] / "end.png", 3.0)
    assert start.shape == (800, 1200, 3)
    plot = start[60:]  # below the bar
    not_white = np.any(plot < 235, axis=-1)
    assert not_white.mean() > 0.05  # not blank: WebGL drew the scene
    grey = (np.abs(plot.astype(int) - plot.mean(axis=-1, keepdims=True)).max(axis=-1) < 6) & (plot.mean(axis=-1) < 200)
    assert grey.sum() > 2000  # the grey robot links
    skin = np.all(np.abs(plot.astype(int) - (242, 196, 168)) < 45, axis=-1) & (plot[..., 0] > plot[..., 2] + 25)
    assert skin.sum() > 50  # the phantom
    moved = np.any(np.abs(start.astype(int) - end.astype(int)) > 30, axis=-1)
    assert moved[60:].sum() > 2000  # scrubbing to the end moves the robot
