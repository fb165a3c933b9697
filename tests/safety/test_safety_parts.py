"""Stage-level tests: the QP projection, conditioning, scenes, configs, plan files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from deepmp_edge.sim.dome import contact_pose, dome_height, dome_mesh, reach

from deepmp_edge.core import promp
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.core.validate import InputError
from deepmp_edge.safety import (
    PlanFormatError,
    SafetyConfig,
    Scene,
    make_safe,
    read_plan,
    scene_from_depth,
    validate_plan_dict,
    write_plan,
)
from deepmp_edge.safety.projection import _matrices, project_weights, solve_joint_qp
from deepmp_edge.safety.start import condition_on_start

CFG = promp.ProMPConfig.for_task("rtp")
LIM = load_panda().limits


def dual_projected_gradient(w0, hess, a, lba, uba, iters=20000):
    """Independent solve of min 1/2 (w-w0)^T H (w-w0) s.t. lba <= A w <= uba: FISTA on the dual.

    With w(lam) = w0 - H^-1 A^T lam, the dual step is the proximal map of the box's support
    function: v = lam + t A w(lam), lam <- v - t clip(v / t, lba, uba) (equalities: lba = uba).

    Stops early only at an exact fixed point (y == lam and the step returns lam bit for bit): every
    later iteration would then repeat it (k enters only through new - lam = 0), so the result is
    bitwise that of all ``iters`` iterations; most cases get there in ~200 (test-suite time).
    """
    hinv = np.linalg.inv(hess)
    t = 1.0 / np.linalg.eigvalsh(a @ hinv @ a.T).max()
    lam = np.zeros(len(a))
    y, k = lam.copy(), 1.0
    for _ in range(iters):
        v = y + t * (a @ (w0 - hinv @ (a.T @ y)))
        new = v - t * np.clip(v / t, lba, uba)
        if np.array_equal(new, lam) and np.array_equal(y, lam):
            break
        k_new = 0.5 * (1 + np.sqrt(1 + 4 * k * k))
        y = new + (k - 1) / k_new * (new - lam)
        lam, k = new, k_new
    return w0 - hinv @ (a.T @ lam)


def _kkt_ok(w, w0, hess, a, lba, uba, tol=1e-7):
    """Primal feasibility and optimality: the gradient is a non-negative combination of the
    active constraints' outward normals (checked by least squares on the active set)."""
    r = a @ w
    assert np.all(r >= lba - tol) and np.all(r <= uba + tol)
    g = hess @ (w - w0)
    act_u, act_l = np.abs(r - uba) < 1e-6, np.abs(r - lba) < 1e-6
    cols = np.vstack([a[act_u], -a[act_l]])  # -g = sum mu_i n_i, mu >= 0 (equalities: both)
    mu, *_ = np.linalg.lstsq(cols.T, -g, rcond=None)
    np.testing.assert_allclose(cols.T @ mu, -g, atol=1e-6)
    free = np.concatenate([(lba == uba)[act_u], (lba == uba)[act_l]])
    assert np.all(mu[~free] >= -1e-6)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), excess=st.floats(0.005, 0.1))
def test_projection_is_the_qp_optimum(seed, excess):
    rng = np.random.default_rng(seed)
    _, hess, a = _matrices(CFG, 60)
    start = 0.5 * (LIM.lower[0] + LIM.upper[0]) + rng.uniform(-0.5, 0.5)
    lo, hi = LIM.lower[0] + 0.02, LIM.upper[0] - 0.02
    w0 = np.linspace(start, hi + excess, CFG.n_basis) + 0.02 * rng.standard_normal(CFG.n_basis)
    w0[0] = start
    lba = np.concatenate([np.full(60, lo), [start]])
    uba = np.concatenate([np.full(60, hi), [start]])
    w = solve_joint_qp(w0, hess, a, lba, uba)
    _kkt_ok(w, w0, hess, a, lba, uba)
    ref = dual_projected_gradient(w0, hess, a, lba, uba, iters=20000)
    np.testing.assert_allclose(w, ref, atol=2e-4)


def test_projection_leaves_feasible_trajectory_unchanged():
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), CFG)
    res = project_weights(w, HOME, CFG, LIM.lower, LIM.upper, 0.02)
    assert res.projected_joints == () and res.max_correction == 0.0
    np.testing.assert_array_equal(res.weights, w)
    # and the QP itself, asked anyway, returns the same weights
    _, hess, a = _matrices(CFG, 300)
    j = 3
    wj = w.reshape(7, -1)[j]
    q0 = a[-1] @ wj  # the trajectory's own start, so the equality row is satisfied too
    lba = np.concatenate([np.full(300, LIM.lower[j] + 0.02), [q0]])
    uba = np.concatenate([np.full(300, LIM.upper[j] - 0.02), [q0]])
    np.testing.assert_allclose(solve_joint_qp(wj, hess, a, lba, uba), wj, atol=1e-9)


def test_projection_keeps_the_start_and_certifies_every_instant():
    q = reach(contact_pose(0.002))
    q[:, 0] += (LIM.upper[0] + 0.05 - q[:, 0].max()) * np.sin(np.pi * promp.phase(150)) ** 2
    res = project_weights(promp.trajectory_to_weights(q, CFG), q[0], CFG, LIM.lower, LIM.upper, 0.02)
    assert res.projected_joints == (0,)
    dense = promp.weights_to_trajectory(res.weights, CFG, z=np.linspace(0, 1, 20001))
    assert dense[:, 0].max() <= LIM.upper[0] - 0.02 + res.excursion_bound[0] + 1e-12
    assert dense[0, 0] == pytest.approx(q[0, 0], abs=1e-9)  # the projected joint starts at the state


def test_conditioning_moves_the_start_exactly_and_is_local():
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), CFG)
    res = condition_on_start(w, HOME + 0.05, CFG)
    q = promp.weights_to_trajectory(res.weights, CFG)
    np.testing.assert_allclose(q[0], HOME + 0.05, atol=1e-8)
    q_in = promp.weights_to_trajectory(w, CFG)
    assert np.abs(q[-1] - q_in[-1]).max() < 1e-3  # the goal barely moves with a narrow basis
    cov = np.eye(CFG.n_weights) * 1e-4
    res2 = condition_on_start(w, HOME + 0.05, CFG, weight_cov=cov)
    np.testing.assert_allclose(promp.weights_to_trajectory(res2.weights, CFG)[0], HOME + 0.05, atol=1e-8)


def test_scene_from_depth_fits_the_table_and_the_dome():
    ext = camera_extrinsics(HOME)
    cam = ext[:3, 3]
    # ray-cast the dome + table for every pixel
    v, u = np.mgrid[0 : D435I.height, 0 : D435I.width]
    rays = np.stack([(u - D435I.cx) / D435I.fx, (v - D435I.cy) / D435I.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs = rays @ ext[:3, :3].T
    depth = np.zeros(len(rays))
    t_lo = np.zeros(len(rays))
    t_hi = (cam[2] - 0.0) / -dirs[:, 2]  # z along the optical axis at which the table is hit
    for _ in range(40):  # bisection on f(t) = height - surface(x, y)
        mid = 0.5 * (t_lo + t_hi)
        p = cam + mid[:, None] * dirs
        above = p[:, 2] > dome_height(p[:, :2])
        t_lo, t_hi = np.where(above, mid, t_lo), np.where(above, t_hi, mid)
    depth = t_hi.reshape(D435I.height, D435I.width).astype(np.float32)
    depth[:5, :5] = 0.0  # a few invalid pixels
    scene = scene_from_depth(depth, D435I, ext)
    assert abs(scene.table_height) < 1e-3
    assert 500 < len(scene.phantom_faces) < 10000
    xy = np.array([[0.5, -0.08], [0.53, -0.06], [0.46, -0.1]])
    np.testing.assert_allclose(scene.surface_height(xy), dome_height(xy), atol=2e-3)
    with pytest.raises(ValueError):
        scene_from_depth(np.zeros((480, 640), np.float32), D435I, ext)


def test_config_loads_defaults_and_rejects_bad_files(tmp_path):
    cfg = SafetyConfig.load()
    assert cfg == SafetyConfig()  # defaults.json and the dataclass agree
    assert json.loads(json.dumps(cfg.to_dict())) == cfg.to_dict()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"position_margin": -1}))
    with pytest.raises(InputError, match="position_margin"):
        SafetyConfig.load(bad)
    bad.write_text(json.dumps({"nonsense": 1}))
    with pytest.raises(InputError, match="nonsense"):
        SafetyConfig.load(bad)


def test_scene_validates_its_mesh():
    v, f = dome_mesh()
    with pytest.raises(ValueError, match="phantom_faces"):
        Scene(0.0, v, f + len(v))
    with pytest.raises(ValueError, match="phantom_faces"):
        Scene(0.0, v, f.astype(float))


def test_plan_file_round_trip_and_schema(tmp_path):
    v, f = dome_mesh()
    scene = Scene(0.0, v, f)
    plan = make_safe(reach(contact_pose(0.002)), HOME, scene, "rtp", SafetyConfig(), CFG)
    path = tmp_path / "plan.json"
    write_plan(path, plan, {"model": "cnn", "weights": plan.weights})
    d = read_plan(path)
    assert d["metadata"]["model"] == "cnn" and len(d["trajectory"]["points"]) == len(plan.t)
    q = np.array([p["positions"] for p in d["trajectory"]["points"]])
    np.testing.assert_allclose(q, plan.q)
    assert d["metadata"]["safety_report"]["passed"] and d["metadata"]["safety_report"]["config"] == SafetyConfig().to_dict()
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind
    broken = json.loads(path.read_text())
    broken["trajectory"]["points"][3]["positions"] = broken["trajectory"]["points"][3]["positions"][:6]
    with pytest.raises(PlanFormatError, match=r"points\[3\]\.positions"):
        validate_plan_dict(broken)
    broken = json.loads(path.read_text())
    broken["trajectory"]["points"][5]["time_from_start"] = broken["trajectory"]["points"][4]["time_from_start"]
    with pytest.raises(PlanFormatError, match="increase"):
        validate_plan_dict(broken)
    (tmp_path / "x.json").write_text("{")
    with pytest.raises(PlanFormatError, match="x.json"):
        read_plan(tmp_path / "x.json")
    with pytest.raises(ValueError, match="reserved"):
        write_plan(path, plan, {"safety_report": {}})


def test_normal_depth_is_the_distance_to_the_sloped_plane():
    """On a 45-degree roof the vertical depth is sqrt(2) times the depth along the normal."""
    from deepmp_edge.safety.ray_depth import normal_depth, vertical_depth

    v = np.array([[0.0, -1.0, 0.0], [1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    p = np.array([[0.5, 0.0, 0.5 - 0.01], [0.5, 0.0, 0.6], [3.0, 0.0, -0.02]])
    np.testing.assert_allclose(vertical_depth(p, v, f, 0.0), [0.01, -0.1, 0.02], atol=1e-12)
    np.testing.assert_allclose(normal_depth(p, v, f, 0.0), [0.01 / np.sqrt(2), -0.1 / np.sqrt(2), 0.02], atol=1e-12)
    scene = Scene(0.0, v, f)
    np.testing.assert_allclose(scene.normal_depth(p[:1]), [0.01 / np.sqrt(2)], rtol=0.05)


def test_depth_holes_are_filled_with_the_nearer_surface():
    from deepmp_edge.safety.scene import fill_holes

    d = np.full((40, 40), 0.6, dtype=np.float32)
    d[10:20, 10:20] = 0.5
    d[14:16, 14:16] = 0.0  # a hole in the near object
    d[30:34, 30:34] = 0.0  # a hole in the table
    out = fill_holes(d)
    assert np.all(out > 0)
    np.testing.assert_allclose(out[14:16, 14:16], 0.5)
    np.testing.assert_allclose(out[30:34, 30:34], 0.6)


def test_tactile_depths_are_the_exact_deepest_normal_depths():
    """Stage 3 evaluates the normal depth only where a point can be the deepest of its pose: the
    deepest and the contact point's depth equal the brute-force ones on points around the dome
    (above, pressing in, on its slopes and off it), and the slope bound holds at every point."""
    from deepmp_edge.safety.contact_rules import _slope_factor, tactile_depths
    from deepmp_edge.safety.scene import RASTER_RES
    from deepmp_edge.sim.dome import DOME_CENTRE, dome_mesh

    v, f = dome_mesh()
    scene = Scene(0.0, v, f)
    rng = np.random.default_rng(11)
    k, n = 400, 41
    centre = np.c_[DOME_CENTRE + rng.uniform(-0.12, 0.12, (k, 2)), np.zeros(k)]
    centre[:, 2] = scene.surface_height(centre[:, :2]) + rng.uniform(-0.012, 0.05, k)
    pts = centre[:, None] + rng.normal(0, 0.012, (k, n, 3))
    brute = scene.normal_depth(pts.reshape(-1, 3)).reshape(k, n)
    deepest, contact = tactile_depths(scene, pts)
    np.testing.assert_array_equal(deepest, brute.max(axis=1))
    np.testing.assert_array_equal(contact, brute[:, -1])
    assert (brute.max(axis=1) > 0).mean() > 0.2 and (brute.max(axis=1) < 0).mean() > 0.2  # both kinds
    flat = pts.reshape(-1, 3)
    vert = scene.depth(flat)
    origin, factor, pad = _slope_factor(scene)
    idx = np.clip(np.floor((flat[:, :2] - origin) / RASTER_RES).astype(int) + pad, 0, np.array(factor.shape) - 1)
    s = factor[idx[:, 0], idx[:, 1]]
    ok = np.abs(vert) > 1e-9
    assert np.all(np.abs(brute.ravel()[ok]) >= s[ok] * np.abs(vert[ok]) - 1e-12)
    assert np.median(s) > 0.3  # and it is a useful bound (the dome is steep at its rim)
