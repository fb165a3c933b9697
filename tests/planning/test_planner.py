"""The edge planner end to end: simulated frames -> verified plan files, and every refusal."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge import safety
from deepmp_edge.cli import app
from deepmp_edge.sim.demonstrations import wpp_phantom
from deepmp_edge.sim.render import Box, render_scene
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.core.errors import Refusal
from deepmp_edge.planning.planner import OutOfDistribution, Planner
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.io.zoo import ZOO_DIR

MODEL = "cnn_residual"
runner = CliRunner()


def save_frame(folder, name, rgb, depth):
    img, dep = folder / f"{name}.png", folder / f"{name}.npy"
    cv2.imwrite(str(img), rgb[:, :, ::-1])
    np.save(dep, depth)
    return img, dep


@pytest.fixture(scope="module")
def planner():
    return Planner(model=MODEL, threads=1)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Rendered frames: three RTP scenes in region A, one WPP configuration, and OOD scenes."""
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(11)
    out = {"dir": folder, "rtp": []}
    for k in range(3):
        ph = Phantom(0.425 + rng.uniform(-0.03, 0.03), -0.03 + rng.uniform(-0.03, 0.03), rng.uniform(-np.pi, np.pi))
        rgb, depth = render_scene(ph, rng)
        out["rtp"].append((ph, rgb, depth, *save_frame(folder, f"rtp{k}", rgb, depth)))
    # a WPP frame on which the zoo's learned wedge paths are (partly) executable: most learned
    # paths are refused by the safety stage (see the benchmarks), so the tests pin one scene
    ph = wpp_phantom("II")
    rgb, depth = render_scene(ph, np.random.default_rng(13))
    out["wpp"] = (ph, rgb, depth, *save_frame(folder, "wpp", rgb, depth))
    rgb, depth = render_scene(None, rng)
    out["bare"] = save_frame(folder, "bare", rgb, depth)
    rgb, depth = render_scene(None, rng, clutter=[Box(0.45, -0.05, 0.4, (0.12, 0.12, 0.06), (0.8, 0.57, 0.45))])
    out["box"] = save_frame(folder, "box", rgb, depth)
    ph, rgb, depth = out["rtp"][0][:3]
    out["black"] = save_frame(folder, "black", np.zeros_like(rgb), depth)
    return out


def test_rtp_contact_lands_within_the_models_test_error(planner, frames):
    card = planner.zoo_model("rtp").card
    ed_a = card["metrics"]["test"]["A"]["ave_ed_mm"]
    errors = []
    for ph, rgb, depth, *_ in frames["rtp"]:
        plan = planner.plan(rgb, depth, task="rtp")
        errors.append(1000 * np.linalg.norm(plan.contact_end - ph.nipple))
        np.testing.assert_allclose(plan.safe.q[0], HOME, atol=1e-6)
    # the mean of three scenes against the card's region-A AveED: twice it, plus 5 mm of the
    # safety stage's own correction, is a generous yet failing bound for a broken pipeline
    assert np.mean(errors) <= 2 * ed_a + 5.0, (errors, ed_a)


def test_cli_plan_writes_a_schema_valid_plan_within_every_limit(frames, tmp_path):
    _, _, _, img, dep = frames["rtp"][0]
    out = tmp_path / "plan.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--out", str(out), "--plot", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    assert "SAFE" in res.output and "contact point" in res.output
    d = safety.read_plan(out)  # raises on any schema violation
    assert d["metadata"]["model"] == f"{MODEL}-rtp" and len(d["metadata"]["model_sha256"]) == 64
    cfg = safety.SafetyConfig.from_dict(d["metadata"]["safety_report"]["config"])
    q = np.array([p["positions"] for p in d["trajectory"]["points"]])
    qd = np.array([p["velocities"] for p in d["trajectory"]["points"]])
    qdd = np.array([p["accelerations"] for p in d["trajectory"]["points"]])
    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"] for p in d["trajectory"]["points"]])
    lim = load_panda().limits
    np.testing.assert_allclose(np.diff(t), 1e-3, atol=1e-9)
    assert np.all(q >= lim.lower + 0.5 * cfg.position_margin) and np.all(q <= lim.upper - 0.5 * cfg.position_margin)
    assert np.all(np.abs(qd) <= lim.velocity) and np.all(np.abs(qdd) <= lim.acceleration)
    np.testing.assert_allclose(q[0], HOME, atol=1e-6)
    assert d["metadata"]["safety_report"]["passed"] is True
    assert (tmp_path / "p.png").stat().st_size > 10_000
    # the independent verifier accepts it, and refuses it once a point is moved
    assert runner.invoke(app, ["verify-plan", str(out), "--depth", str(dep)]).exit_code == 0
    d["trajectory"]["points"][len(d["trajectory"]["points"]) // 2]["positions"][3] += 0.05
    bad = tmp_path / "tampered.json"
    bad.write_text(json.dumps(d))
    assert runner.invoke(app, ["verify-plan", str(bad), "--depth", str(dep)]).exit_code == 3


def test_wpp_plan_from_a_wedge_path_number(planner, frames):
    ph, rgb, depth, *_ = frames["wpp"]
    plans, refusals = [], []
    for path in range(1, 8):
        try:
            plans.append(planner.plan(rgb, depth, task="wpp", path=path))
        except Refusal as exc:  # every refusal is typed and one line
            refusals.append(str(exc))
    assert plans, refusals
    assert all(r and "\n" not in r for r in refusals)
    plan = plans[0]
    assert plan.target_pixel is not None and np.all((plan.target_pixel >= 0) & (plan.target_pixel < 256))
    assert plan.safe.report.passed
    # it starts on the nipple and moves away from it
    start, _ = __import__("deepmp_edge.core.robot", fromlist=["forward_kinematics"]).forward_kinematics(plan.safe.q[0])
    assert np.linalg.norm(start[:2] - ph.nipple[:2]) < 0.015
    assert np.linalg.norm(plan.contact_end[:2] - ph.nipple[:2]) > 0.02


def write_bad(folder, kind):
    """A bad input file of each kind named in the planner's input rules."""
    rgb = np.zeros((480, 640, 3), np.uint8)
    good_depth = np.full((480, 640), 0.5, np.float32)
    img, dep = folder / "img.png", folder / "dep.npy"
    cv2.imwrite(str(img), rgb)
    np.save(dep, good_depth)
    if kind == "missing image":
        img.unlink()
    elif kind == "corrupt image":
        img.write_bytes(b"not a png at all")
    elif kind == "grey image":
        cv2.imwrite(str(img), np.zeros((480, 640), np.uint8))
    elif kind == "small image":
        cv2.imwrite(str(img), np.zeros((240, 320, 3), np.uint8))
    elif kind == "nan depth":
        d = good_depth.copy()
        d[:] = np.nan  # REP 118: NaN marks invalid pixels; all invalid is refused
        np.save(dep, d)
    elif kind == "pickled depth":
        np.save(dep, np.array([{"depth": 1}], dtype=object), allow_pickle=True)
    elif kind == "depth shape":
        np.save(dep, good_depth[:, :600])
    elif kind == "depth in mm as float":
        np.save(dep, good_depth * 1000)
    elif kind == "depth dtype":
        np.save(dep, good_depth.astype(np.int32))
    return img, dep


BAD = {
    "missing image": "not found",
    "corrupt image": "not a readable image",
    "grey image": "3-channel",
    "small image": "640x480",
    "nan depth": "valid",
    "pickled depth": "pickled",
    "depth shape": "shape",
    "depth in mm as float": "millimetres",
    "depth dtype": "dtype",
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(kind, tmp_path):
    img, dep = write_bad(tmp_path, kind)
    out = tmp_path / "plan.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and BAD[kind] in lines[0], res.stderr
    assert not out.exists()


@pytest.mark.parametrize("scene, reason", [("bare", "nothing stands"), ("box", "flat top"), ("black", "texture-free")])
def test_out_of_distribution_frames_exit_3_and_write_nothing(frames, tmp_path, scene, reason):
    img, dep = frames[scene]
    out = tmp_path / "plan.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--out", str(out)])
    assert res.exit_code == 3, res.output
    assert "out of distribution" in res.stderr and reason in res.stderr
    assert not out.exists()


def test_out_of_distribution_raises_in_the_python_api(planner, frames):
    img, dep = frames["bare"]
    from deepmp_edge.io.inputs import read_depth, read_image

    with pytest.raises(OutOfDistribution, match="no phantom"):
        planner.plan(read_image(img, planner.intrinsics()), read_depth(dep, planner.intrinsics()))


def test_tampered_model_exits_3_and_writes_nothing(frames, tmp_path):
    zoo = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, zoo)
    onnx_file = zoo / json.loads((zoo / "manifest.json").read_text())["models"][f"{MODEL}-rtp"]["file"]
    raw = bytearray(onnx_file.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    onnx_file.write_bytes(bytes(raw))
    _, _, _, img, dep = frames["rtp"][0]
    out = tmp_path / "plan.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--zoo", str(zoo), "--out", str(out)])
    assert res.exit_code == 3 and "sha256" in res.stderr, res.output
    assert not out.exists()


def test_plan_path_never_imports_torch(frames):
    _, _, _, img, dep = frames["rtp"][0]
    code = (
        "import sys\n"
        "from deepmp_edge.planning.planner import Planner\n"
        "from deepmp_edge.io.inputs import read_image, read_depth\n"
        f"p = Planner(model={MODEL!r})\n"
        f"plan = p.plan(read_image({str(img)!r}, p.intrinsics()), read_depth({str(dep)!r}, p.intrinsics()))\n"
        "assert plan.safe.report.passed\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('OK')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-2000:]


@pytest.fixture(scope="module")
def cli_exam(frames, tmp_path_factory):
    """``deepmp-edge plan --task exam --allow-partial`` on the WPP frame, once for the module."""
    _, _, _, img, dep = frames["wpp"]
    out = tmp_path_factory.mktemp("exam") / "exam.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--task", "exam", "--allow-partial", "--out", str(out),
                              "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout), safety.read_plan(out), out, dep


def test_exam_chains_every_segment_and_starts_each_wedge_where_the_robot_is(cli_exam):
    summary, d, _, _ = cli_exam
    segs = d["metadata"]["segments"]
    tasks = [s["task"] for s in segs]
    assert tasks[0] == "rtp" and tasks[1] == "wpp" and set(tasks[1:]) <= {"wpp", "transfer"}
    q = np.array([p["positions"] for p in d["trajectory"]["points"]])
    nipple_q = q[segs[0]["end_index"]]
    for i, (a, b) in enumerate(zip(tasks, tasks[1:])):  # a wedge follows the reach or a transfer; a transfer
        assert (a, b) in {("rtp", "wpp"), ("rtp", "transfer"), ("wpp", "transfer"), ("transfer", "wpp"),
                          ("transfer", "transfer")}  # leads to a wedge, or back to the nipple to re-posture there
        if (a, b) == ("transfer", "transfer"):
            assert tasks[i + 2] == "wpp"  # never three transfers in a row
            np.testing.assert_allclose(q[segs[i + 1]["start_index"]], nipple_q, atol=1e-9)
    wedges = [s for s in segs if s["task"] == "wpp"]
    assert len(wedges) + len(d["metadata"]["skipped"]) == 7  # every wedge path is either planned or reported
    assert all(s["reason"] and "\n" not in s["reason"] for s in d["metadata"]["skipped"])
    for a, b in zip(segs, segs[1:]):
        assert b["start_index"] == a["end_index"]  # one timeline: each starts where the last ended
    for w in wedges:  # ... and a wedge starts exactly at the robot's state, in contact at the nipple
        np.testing.assert_allclose(q[w["start_index"]], w["safety_report"]["start_state"], atol=1e-9)
        names = {c["name"]: c for c in w["safety_report"]["checks"]}
        assert names["task.wpp.contact_fraction"]["passed"] and names["task.wpp.end_distance"]["passed"]
        assert w["conditioning"] and w["conditioning"][0]["name"] == "surface"
    exam = d["metadata"]["exam"]
    assert exam["wedges"] == len(wedges) and exam["allow_partial"] is True and 0 < exam["coverage"] <= 1
    assert len(summary["segments"]) == len(segs) and summary["segments"][0]["task"] == "rtp"


def test_exam_file_passes_the_gate_and_a_moved_task_goal_does_not(cli_exam, tmp_path):
    _, d, out, dep = cli_exam
    res = runner.invoke(app, ["verify-plan", str(out), "--depth", str(dep)])
    assert res.exit_code == 0, res.output
    # the gate redoes the task checks from the file: a wedge whose declared goal is moved 3 cm
    # no longer reaches it, and the file is refused naming the check
    w = next(s for s in d["metadata"]["segments"] if s["task"] == "wpp")
    w["task_goal"]["goal"][1] += 0.03
    bad = tmp_path / "moved-goal.json"
    bad.write_text(json.dumps(d))
    res = runner.invoke(app, ["verify-plan", str(bad), "--depth", str(dep)])
    assert res.exit_code == 3 and "task" in res.stderr, res.output


def _one_line_refusal(res, *words):
    assert res.exit_code == 3, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("refused:"), res.stderr
    assert all(w in lines[0] for w in words), lines[0]


def test_cli_refuses_a_wedge_away_from_the_nipple_with_one_line(frames, tmp_path):
    _, _, _, img, dep = frames["wpp"]
    out = tmp_path / "wpp.json"
    home = ",".join(f"{v:.6f}" for v in HOME)
    res = runner.invoke(app, ["plan", str(img), str(dep), "--task", "wpp", "--path", "1", "--start", home,
                              "--out", str(out)])
    _one_line_refusal(res, "from the nipple")
    assert not out.exists()


def test_cli_refuses_an_incomplete_exam_unless_partial_is_allowed(frames, tmp_path, monkeypatch):
    from deepmp_edge.core.errors import Refusal
    from deepmp_edge.planning import exam as exam_mod

    calls = []

    def no_wedge(planner, perception, path, nipple_q, q_now, known=None, back=None):
        calls.append(path)
        raise Refusal(f"wedge {path} refused for the test")

    monkeypatch.setattr(exam_mod, "_first_wedge", lambda planner, perception, path, nipple_q: exam_mod._Refused("for the test"))
    monkeypatch.setattr(exam_mod, "_wedge", no_wedge)  # every wedge's search refuses it
    _, _, _, img, dep = frames["wpp"]
    out = tmp_path / "exam.json"
    res = runner.invoke(app, ["plan", str(img), str(dep), "--task", "exam", "--out", str(out)])
    _one_line_refusal(res, "exam incomplete", "exam.wedges", "wedge 1 refused")
    assert calls == list(range(1, 8)) and not out.exists()
    res = runner.invoke(app, ["plan", str(img), str(dep), "--task", "exam", "--allow-partial", "--out", str(out)])
    _one_line_refusal(res, "exam incomplete")  # not even partial: no wedge at all
    assert not out.exists()


def test_pure_model_mode_keeps_the_papers_setting(planner, frames):
    ph, rgb, depth, *_ = frames["rtp"][0]
    raw = planner.plan(rgb, depth, task="rtp", conditioning=False)
    cond = planner.plan(rgb, depth, task="rtp")
    assert raw.conditioning == [] and raw.goal is None
    assert not any(c.name.startswith("task.") for c in raw.safe.report.checks)
    assert any(c.name == "task.rtp.goal_distance" and c.passed for c in cond.safe.report.checks)
    # conditioning on the measured nipple lands closer to the true nipple than the raw network
    err = [np.linalg.norm(p.contact_end[:2] - ph.nipple[:2]) for p in (raw, cond)]
    assert err[1] < 0.008 and err[1] <= err[0] + 1e-3, err


def test_a_model_that_predicts_another_scene_is_refused_not_bent(planner, frames, monkeypatch):
    from deepmp_edge.planning import planner as planner_mod

    ph, rgb, depth, *_ = frames["rtp"][0]
    real = planner_mod.Planner.predict

    def elsewhere(self, perception, task, target_pixel=None, start_state=None):
        pred = real(self, perception, task, target_pixel, start_state)
        traj = pred.trajectory.copy()
        traj[:, 0] += np.linspace(0.0, 0.35, len(traj))  # the base turns 0.35 rad further: ~15 cm away
        return planner_mod.Prediction(pred.card, traj, planner_mod.promp.trajectory_to_weights(traj, pred.card.promp),
                                      pred.ood_score, pred.target_pixel)

    monkeypatch.setattr(planner_mod.Planner, "predict", elsewhere)
    with pytest.raises(planner_mod.ConditioningRefusal, match="does not predict this scene"):
        planner.plan(rgb, depth, task="rtp")
