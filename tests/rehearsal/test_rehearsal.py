"""Rehearsal in MuJoCo (:mod:`deepmp_edge.rehearsal`): force, contact, tracking, the analytic press.

Skipped as a whole when mujoco (the ``sim`` extra) is not installed.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from typer.testing import CliRunner  # noqa: E402

from deepmp_edge.cli import EXIT_BAD_INPUT, EXIT_REFUSED, app  # noqa: E402
from deepmp_edge.core.geometry import min_jerk_motion  # noqa: E402
from deepmp_edge.core.robot import HOME, forward_kinematics, inverse_kinematics, load_panda  # noqa: E402
from deepmp_edge.rehearsal import (  # noqa: E402
    ContactRefusal,
    PatchForceRefusal,
    RehearsalConfig,
    TorqueRefusal,
    TrackingRefusal,
    as_timeline,
    load_plan,
    rehearse_plan,
)
from deepmp_edge.rehearsal.config import patch_stiffness, silicone_modulus  # noqa: E402
from deepmp_edge.rehearsal.model import build_model  # noqa: E402
from deepmp_edge.rehearsal.run import simulate  # noqa: E402
from deepmp_edge.safety import SafetyConfig, SafetyReport, Scene, write_plan  # noqa: E402
from deepmp_edge.sim.dome import DOME_CENTRE, DOME_HEIGHT, contact_pose, dome_height, dome_mesh  # noqa: E402

DT = 0.001


class _Plan:
    """A hand-made 1 kHz plan (not through the safety stage) that write_plan accepts."""

    def __init__(self, q: np.ndarray, task: str = "rtp", config: SafetyConfig | None = None):
        self.t = DT * np.arange(len(q))
        self.q = q
        self.qd = np.gradient(q, DT, axis=0)
        self.qdd = np.gradient(self.qd, DT, axis=0)
        self.report = SafetyReport(task=task, config=(config or SafetyConfig()).to_dict(), start_state=q[0].tolist())


def _motion(knots: list[np.ndarray], seconds: list[float]) -> np.ndarray:
    """Minimum-jerk joint motion through ``knots``, each leg ``seconds[i]`` long (a hold: same knot)."""
    legs = [min_jerk_motion(a, b, int(round(s / DT)) + 1) for a, b, s in zip(knots[:-1], knots[1:], seconds)]
    return np.vstack([legs[0]] + [leg[1:] for leg in legs[1:]])


@pytest.fixture(scope="module")
def dome():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


@pytest.fixture(scope="module")
def dome_depth():
    """Depth image of the dome scene as the wrist camera at home sees it (ray-marched)."""
    from deepmp_edge.core.camera import D435I, camera_extrinsics, pixel_rays

    t = camera_extrinsics()
    u, v = np.meshgrid(np.arange(D435I.width), np.arange(D435I.height))
    x, y = pixel_rays(u, v, D435I)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1) @ t[:3, :3].T  # base-frame ray per unit depth
    o = t[:3, 3]
    lo, hi = np.full(x.shape, 0.2), np.full(x.shape, 1.5)
    for _ in range(26):  # bisection (1.3 m / 2^26 = 0.02 um) on z(depth) - surface(xy(depth)) = 0
        mid = (lo + hi) / 2
        p = o + mid[..., None] * rays
        above = p[..., 2] > dome_height(p[..., :2])
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    return ((lo + hi) / 2).astype(np.float32)


@pytest.fixture(scope="module")
def above():
    return contact_pose(-0.03)  # contact point 30 mm above the dome's apex, pointing down its normal


def _write(tmp_path, name, q, task="rtp", config=None):
    path = tmp_path / f"{name}.json"
    write_plan(path, _Plan(q, task, config), {"model": "test"})
    return path


def test_a_20_mm_press_is_refused_on_force_unless_the_recorded_controller_yields(dome, above, tmp_path):
    """A gentle press passes. A 20 mm press is refused on force when reached at free-motion speed
    (the arm's momentum, whatever the controller) and when the plan records a stiff contact
    controller; with the default controller (600 N/m along the finger axis, clipped at 10 N) the
    slow 20 mm press is held by the two springs in series (9.5 N), the finger yielding > 10 mm."""
    cfg = RehearsalConfig()
    gentle = _write(tmp_path, "gentle", _motion([above, contact_pose(0.002), contact_pose(0.002)], [1.5, 0.5]))
    rep = rehearse_plan(gentle, scene=dome)
    assert rep.passed
    seg = rep.segments[0]
    assert 0.5 < seg["peak_patch_force"] < cfg.force_limit and seg["other_contacts"] == []
    assert seg["contact_mode_time"] > 0.5 and seg["saturated_time"] == 0.0
    fast = _write(tmp_path, "fast", _motion([above, contact_pose(0.020), contact_pose(0.020)], [0.2, 0.5]))
    with pytest.raises(PatchForceRefusal) as exc:
        rehearse_plan(fast, scene=dome)
    assert exc.value.rule == "patch_force" and "patch_force" in str(exc.value)
    assert exc.value.report.segments[0]["peak_patch_force"] > cfg.force_limit
    slow = _motion([above, contact_pose(0.020), contact_pose(0.020)], [1.5, 0.5])
    stiff = SafetyConfig().with_(contact_normal_stiffness=20000.0, contact_force_saturation=200.0)
    with pytest.raises(PatchForceRefusal) as exc:
        rehearse_plan(_write(tmp_path, "stiff", slow, config=stiff), scene=dome)
    stiff_seg = exc.value.report.segments[0]
    assert exc.value.report.config["contact_stiffness"] == 20000.0  # the plan's recorded controller
    held = rehearse_plan(_write(tmp_path, "held", slow), scene=dome)
    held_seg = held.segments[0]
    series = 0.020 / (1 / patch_stiffness(silicone_modulus(cfg.stiffness)) + 1 / cfg.contact_stiffness)  # 9.5 N
    assert held.passed and held_seg["peak_yield"] > 0.010
    assert 0.8 * series < held_seg["final_patch_force"] < 1.2 * series
    assert held_seg["peak_patch_force"] <= min(cfg.force_limit, 1.2 * cfg.contact_force_saturation) < stiff_seg["peak_patch_force"]
    assert stiff_seg["peak_indentation"] > 3 * seg["peak_indentation"]


@pytest.fixture(scope="module")
def plateau():
    """A flat-topped phantom: 50 mm high over 16 x 16 cm around (0.5, -0.08), on a 5 mm grid."""
    xs, ys = np.arange(0.40, 0.6001, 0.005), np.arange(-0.18, 0.0201, 0.005)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    top = (np.abs(gx - 0.5) <= 0.08) & (np.abs(gy + 0.08) <= 0.08)
    v = np.column_stack([gx.ravel(), gy.ravel(), np.where(top, 0.05, 0.0).ravel()])
    n = len(ys)
    i, j = np.meshgrid(np.arange(len(xs) - 1), np.arange(n - 1), indexing="ij")
    a, b, c, e = (i * n + j).ravel(), (i * n + j + 1).ravel(), ((i + 1) * n + j).ravel(), ((i + 1) * n + j + 1).ravel()
    return Scene(0.0, v, np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, e])]))


def test_static_press_force_matches_the_series_spring_estimate(plateau):
    """Hold the contact point ``d`` below a flat skin (frictionless, finger axis vertical): the
    skin's spring K in series with the controller's compliance along the finger axis gives
    F = K d / (1 + K c). Contact mode (the controller the robot runs near the skin): c = 1 / k_n,
    the normal spring alone. Free mode (the joint impedance; no scene given): c = J_z Kp^-1 J_z^T
    at the reached pose. Tolerance 3 %: the contact's own compliance behind the spring, the
    linearisation and (contact mode) the tendons' 20 ms updates are neglected."""
    import pinocchio as pin

    cfg = replace(RehearsalConfig(), friction=0.0)
    down = np.array([0.0, 0.0, -1.0])
    q_above = inverse_kinematics(np.array([0.5, -0.08, 0.08]), axis=down, q0=HOME)
    panda = load_panda()
    data = panda.model.createData()
    for modulus, press in (("ecoflex-0030", 0.010), ("dragonskin-10", 0.004)):
        q_press = inverse_kinematics(np.array([0.5, -0.08, 0.05 - press]), axis=down, q0=q_above)
        q = _motion([q_above, q_press, q_press], [1.0, 1.5])
        k = patch_stiffness(silicone_modulus(modulus))
        sim = build_model(plateau, k, 0.0, cfg)
        for scene in (plateau, None):
            tr = simulate(sim, DT * np.arange(len(q)), q, np.gradient(q, DT, axis=0), cfg, scene=scene)
            last = slice(len(tr.t) - 200, None)  # the final 0.2 s of the hold: at rest
            assert tr.contact_mode[last].all() == (scene is not None)
            f_sim = float(tr.patch_force[last].mean())
            assert np.ptp(tr.patch_force[last]) < 0.01 * f_sim  # static
            if scene is not None:
                c_axis = 1.0 / cfg.contact_stiffness
            else:
                q_end = tr.q[-1]
                pin.framesForwardKinematics(panda.model, data, q_end)
                jac = pin.computeFrameJacobian(panda.model, data, q_end, panda.contact_frame,
                                               pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
                c_axis = (jac[:3] @ np.diag(1.0 / np.asarray(cfg.kp)) @ jac[:3].T)[2, 2]
            f_est = k * press / (1.0 + k * c_axis)
            assert f_sim == pytest.approx(f_est, rel=0.03), (modulus, scene is not None)
            # the spring carries exactly what the contact does: K x at rest
            assert f_sim == pytest.approx(k * tr.indentation[last].mean(), rel=1e-2)


def test_stiffer_skin_and_higher_skin_press_harder_across_the_sweep(dome, above, tmp_path):
    path = _write(tmp_path, "sweep", _motion([above, contact_pose(0.005), contact_pose(0.005)], [1.5, 0.5]))
    rep = rehearse_plan(path, scene=dome, sweep=True, raise_on_fail=False)
    cases = {(c["stiffness_factor"], round(1000 * c["skin_offset_m"])): c["peak_patch_force"] for c in rep.sweep["cases"]}
    assert len(cases) == 9
    for off in (-3, 0, 3):
        assert cases[(0.5, off)] < cases[(1.0, off)] < cases[(2.0, off)]
    for f in (0.5, 1.0, 2.0):
        assert cases[(f, -3)] < cases[(f, 0)] < cases[(f, 3)]
    assert rep.sweep["worst_patch_force"] == max(cases.values())
    assert rep.sweep["all_passed"] == all(c["passed"] for c in rep.sweep["cases"])
    assert rep.passed == rep.sweep["all_passed"]


def test_grazing_the_table_with_the_hand_is_refused_on_contact(tmp_path):
    """The hand on its side (its wide y axis down) lowered until its edge is 3 mm below the table."""
    rot = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # hand x, y, z in the base frame
    xy = np.array([0.55, -0.30])
    table = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    q_hi = inverse_kinematics(np.array([*xy, 0.15]), rotation=rot, frame="panda_hand", q0=HOME)
    sim = build_model(table, 2000.0)
    m, d = sim.model, mujoco.MjData(sim.model)
    d.qpos[sim.arm_qpos] = q_hi
    mujoco.mj_kinematics(m, d)
    hand = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name == "panda_hand"][0]
    verts = m.mesh_vert[m.mesh_vertadr[m.geom_dataid[hand]]: m.mesh_vertadr[m.geom_dataid[hand]] + m.mesh_vertnum[m.geom_dataid[hand]]]
    low = float((verts @ d.geom_xmat[hand].reshape(3, 3).T + d.geom_xpos[hand])[:, 2].min())
    q_graze = inverse_kinematics(np.array([*xy, 0.15 - low - 0.003]), rotation=rot, frame="panda_hand", q0=q_hi)
    q_near = inverse_kinematics(np.array([*xy, 0.15 - low + 0.03]), rotation=rot, frame="panda_hand", q0=q_hi)
    path = _write(tmp_path, "graze", _motion([HOME, q_near, q_graze, q_graze], [4.0, 1.0, 0.3]))
    with pytest.raises(ContactRefusal) as exc:
        rehearse_plan(path, scene=table)
    assert exc.value.rule == "other_contact"
    assert "panda_hand touches the table" in str(exc.value)
    assert exc.value.report.checks[0]["passed"]  # no force on the patch: it is the hand


def test_a_swing_too_fast_for_the_controller_is_refused_on_tracking_and_torque_is_checked(dome, tmp_path):
    turn = HOME + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # swing the base joint, high above everything
    slow = _write(tmp_path, "slow", _motion([HOME, turn], [3.0]))
    rep = rehearse_plan(slow, scene=dome)
    assert rep.segments[0]["tracking_joint"] < RehearsalConfig().tracking_joint
    fast = _write(tmp_path, "fast", _motion([HOME, turn], [0.35]))
    with pytest.raises(TrackingRefusal) as exc:
        rehearse_plan(fast, scene=dome)
    assert exc.value.report.segments[0]["tracking_joint"] > 3 * rep.segments[0]["tracking_joint"]
    # the torque rule on its own: the slow reach needs more than 20 % of some joint's limit (gravity)
    strict = replace(RehearsalConfig(), torque_fraction=0.2)
    with pytest.raises(TorqueRefusal, match="rule 'torque' violated"):
        rehearse_plan(slow, scene=dome, config=strict)
    assert 0.2 < rep.segments[0]["peak_torque_fraction"] < 0.9


def test_without_mujoco_the_rehearsal_says_how_to_install_it(monkeypatch, dome, above, tmp_path):
    import sys

    from deepmp_edge.core.errors import InputError

    path = _write(tmp_path, "p", _motion([HOME, above], [1.0]))
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco -> ImportError
    with pytest.raises(InputError, match=r"deepmp-edge\[sim\]"):
        rehearse_plan(path, scene=dome)


def test_the_contact_site_is_the_reference_kinematics_contact_frame(dome):
    sim = build_model(dome, 2000.0)
    m, d = sim.model, mujoco.MjData(sim.model)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tactile_contact")
    rng = np.random.default_rng(0)
    lim = load_panda().limits
    for _ in range(20):
        q = rng.uniform(lim.lower, lim.upper)
        d.qpos[sim.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[site], forward_kinematics(q)[0], atol=1e-6)


def test_the_phantom_height_field_is_the_scene_surface(dome):
    sim = build_model(dome, 2000.0)
    m, d = sim.model, mujoco.MjData(sim.model)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(1)
    xy = np.vstack([DOME_CENTRE, DOME_CENTRE + rng.uniform(-0.06, 0.06, size=(100, 2))])
    geom = np.zeros(1, dtype=np.int32)
    z = np.array([1.0 - mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
                  for x, y in xy])
    np.testing.assert_allclose(z, dome.surface_height(xy), atol=5e-4)
    assert abs(z[0] - DOME_HEIGHT) < 5e-4


def test_plan_adapter_reads_exam_segments(dome, above, tmp_path):
    q = _motion([above, contact_pose(0.002), contact_pose(0.002)], [1.0, 0.2])
    path = _write(tmp_path, "one", q)
    tl = load_plan(path)
    assert tl.task == "rtp" and len(tl.segments) == 1 and tl.segments[0].end == len(q) - 1
    np.testing.assert_allclose(tl.q, q, atol=1e-12)
    split = as_timeline(_Plan(q), segments=[{"start_index": 0, "end_index": 500, "task": "rtp"},
                                            {"start_index": 500, "end_index": len(q) - 1, "task": "wpp"}])
    assert [s.task for s in split.segments] == ["rtp", "wpp"]
    rep = rehearse_plan(split, scene=dome, raise_on_fail=False)
    assert [s["task"] for s in rep.segments] == ["rtp", "wpp"] and "force_profile" in rep.segments[1]
    assert len(rep.segments[1]["force_profile"]) == 25


def test_cli_rehearse_exit_codes(dome_depth, above, tmp_path):
    depth = tmp_path / "depth.npy"
    np.save(depth, dome_depth)
    gentle = _write(tmp_path, "gentle", _motion([above, contact_pose(0.002), contact_pose(0.002)], [1.5, 0.3]))
    deep = _write(tmp_path, "deep", _motion([above, contact_pose(0.020), contact_pose(0.020)], [0.2, 0.3]))
    runner = CliRunner()
    ok = runner.invoke(app, ["rehearse", str(gentle), "--depth", str(depth), "--out", str(tmp_path / "r.json")])
    assert ok.exit_code == 0, ok.output
    assert json.loads((tmp_path / "r.json").read_text())["config"]["force_limit"] == RehearsalConfig().force_limit
    bad = runner.invoke(app, ["rehearse", str(deep), "--depth", str(depth)])
    assert bad.exit_code == EXIT_REFUSED and "rule 'patch_force' violated" in bad.stderr
    wrong = runner.invoke(app, ["rehearse", str(gentle), "--depth", str(depth), "--stiffness", "jelly"])
    assert wrong.exit_code == EXIT_BAD_INPUT and "stiffness" in wrong.stderr
    fig = tmp_path / "forces.png"
    plotted = runner.invoke(app, ["rehearse", str(gentle), "--depth", str(depth), "--sweep", "--plot", str(fig)])
    assert plotted.exit_code == 0, plotted.output
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 20_000
    assert "contact mode:" in plotted.stdout and "sweep: 9 cases" in plotted.stdout
    assert "wedge contact (least)" in plotted.stdout  # the press has no wedge: '-' in that column, no note
    assert "note:" not in plotted.stdout


def test_the_sweep_names_cases_where_a_wedge_barely_touches():
    from deepmp_edge.cli.rehearse import CONTACT_NOTE, _contact_note

    def case(f, off, share):
        return {"stiffness_factor": f, "skin_offset_m": off, "min_wedge_contact_share": share}

    good = [case(1.0, 0.0, CONTACT_NOTE), case(2.0, 0.003, 1.0), case(0.5, 0.0, float("nan"))]
    assert _contact_note(good) == []
    (note,) = _contact_note(good + [case(2.0, -0.003, 0.29), case(0.5, -0.003, 0.45)])
    assert "in 2 of 5 sweep cases" in note and "least 29 % at stiffness x2, skin -3 mm" in note


def test_the_rehearsal_runs_the_controller_the_plan_records_but_never_a_looser_force_limit():
    recorded = SafetyConfig().with_(contact_normal_stiffness=900.0, contact_force_saturation=7.0,
                                    rehearsal_force_limit=60.0).to_dict()
    cfg = RehearsalConfig.from_safety(recorded)
    assert (cfg.contact_stiffness, cfg.contact_force_saturation) == (900.0, 7.0)
    assert cfg.force_limit == SafetyConfig().rehearsal_force_limit == 15.0
    assert RehearsalConfig.from_safety(SafetyConfig().with_(rehearsal_force_limit=8.0)).force_limit == 8.0
    assert RehearsalConfig.from_safety(None) == RehearsalConfig()
    from deepmp_edge.core.errors import InputError

    with pytest.raises(InputError, match="contact_normal_stiffness"):
        RehearsalConfig.from_safety({"contact_normal_stiffness": "stiff"})


def test_contact_mode_is_over_the_phantom_and_near_its_skin_only(dome):
    from deepmp_edge.rehearsal.control import contact_mode

    apex = np.array([*DOME_CENTRE, DOME_HEIGHT])
    pts = np.array([apex + [0, 0, 0.029], apex + [0, 0, 0.031], apex - [0, 0, 0.003],
                    [0.2, 0.3, 0.005]])  # near, too high, in the skin, over the bare table
    assert contact_mode(dome, pts, 0.03).tolist() == [True, False, True, False]
    assert not contact_mode(None, pts, 0.03).any()


def test_wilson_interval_matches_known_values():
    from deepmp_edge.rehearsal.heldout import wilson

    p, lo, hi = wilson(10, 10)
    assert p == 1.0 and lo == pytest.approx(0.7225, abs=1e-3) and hi == 1.0
    p, lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-3), pytest.approx(0.7634, abs=1e-3))
    assert np.isnan(wilson(0, 0)[0])


@pytest.mark.slow
def test_the_planners_exam_passes_and_its_first_wedge_passes_the_sweep(tmp_path):
    """An examination planned by the planner (WPP configuration I, fresh render) written to a file,
    rehearsed whole; its reach and first wedge path also across the robustness sweep."""
    from deepmp_edge.planning.exam import plan_exam
    from deepmp_edge.planning.plan_file import write_plans
    from deepmp_edge.planning.planner import Planner
    from deepmp_edge.rehearsal import PlanTimeline
    from deepmp_edge.sim.demonstrations import WPP_CONFIGURATIONS
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    x, y, yaw = list(WPP_CONFIGURATIONS.values())[0]
    rgb, depth = render_scene(Phantom(x, y, yaw), np.random.default_rng(7))
    exam = plan_exam(Planner(), rgb, depth, allow_partial=True)
    assert len(exam.wedges) >= 3
    path = tmp_path / "exam.json"
    write_plans(path, exam.segments, exam.skipped, exam=exam.summary())
    rep = rehearse_plan(path, depth)
    assert rep.passed, rep.failed()
    assert [s["task"] for s in rep.segments][:2] == ["rtp", "wpp"]
    wedges = [s for s in rep.segments if s["task"] == "wpp"]
    assert all(s["other_contacts"] == [] and 0.5 < s["peak_patch_force"] < RehearsalConfig().force_limit for s in wedges)
    assert all(s["contact_share"] > 0.5 for s in wedges)  # the wedges do palpate
    tl = load_plan(path)
    end = tl.segments[1].end
    head = PlanTimeline(tl.t[: end + 1], tl.q[: end + 1], tl.qd[: end + 1], tl.segments[:2], "exam", config=tl.config)
    swept = rehearse_plan(head, depth, sweep=True, raise_on_fail=False)
    assert swept.sweep["all_passed"], swept.sweep["cases"]
    assert swept.sweep["worst_patch_force"] <= RehearsalConfig().force_limit


def test_the_cli_and_the_planner_do_not_import_mujoco():
    import subprocess
    import sys

    code = ("import sys, deepmp_edge.cli, deepmp_edge.planning.planner, deepmp_edge.rehearsal; "
            "assert 'mujoco' not in sys.modules, 'mujoco imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
