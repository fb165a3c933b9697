"""Stage 3's tier one: the sphere model encloses the meshes, and never clears what the meshes refuse."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, inverse_kinematics, load_panda
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety import spheres as sp
from deepmp_edge.safety import sphere_tier as st
from deepmp_edge.safety.collision import check_collisions
from deepmp_edge.safety.mesh_tier import _collide, _distance, _fcl_phantom, _fcl_robot, _place, posed_vertices
from deepmp_edge.safety.sphere_tier import sphere_bounds
from deepmp_edge.safety.report import CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.sim.dome import DOME_CENTRE, contact_pose, dome_mesh, reach

GEO = robot_geometry()
SAFETY = SafetyConfig.load()
RTP = promp.ProMPConfig.for_task("rtp")


@pytest.fixture(scope="module")
def model():
    return sp.sphere_model(GEO)


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _outside(points, model, g):
    s = slice(model.starts[g], model.starts[g] + model.counts[g])
    d = np.linalg.norm(points[:, None] - model.centres[s][None], axis=2) - model.radii[s][None]
    return d.min(axis=1)  # > 0: outside every sphere of g


def test_no_mesh_vertex_lies_outside_its_spheres(model):
    worst = [float(_outside(np.asarray(GEO.vertices[g]), model, g).max()) for g in range(len(GEO.names))]
    assert max(worst) <= 0.0, dict(zip(GEO.names, worst))
    assert sp.encloses_vertices(model, GEO) <= 0.0


def test_spheres_hold_the_whole_surface_and_every_box(model):
    """Random points on every triangle (not only the vertices), and inside every box."""
    rng = np.random.default_rng(0)
    for g in range(len(GEO.names)):
        tri = np.asarray(GEO.vertices[g])[GEO.faces[g]]
        u = rng.random((4000, 2))
        u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
        fi = rng.integers(0, len(tri), 4000)
        p = tri[fi, 0] + u[:, :1] * (tri[fi, 1] - tri[fi, 0]) + u[:, 1:] * (tri[fi, 2] - tri[fi, 0])
        assert _outside(p, model, g).max() <= 1e-12, GEO.names[g]
        if GEO.boxes[g] is not None:
            local = rng.uniform(-1, 1, (2000, 3)) * GEO.boxes[g]
            m = GEO.box_poses[g]
            assert _outside(local @ m[:3, :3].T + m[:3, 3], model, g).max() <= 1e-12, GEO.names[g]


def test_subdivision_tiles_each_triangle():
    v = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.05, 0.02]])
    corners, parent = sp.subdivide(v, np.array([[0, 1, 2]]), 0.01)
    area = lambda t: 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)  # noqa: E731
    assert area(corners).sum() == pytest.approx(area(v[None])[0], rel=1e-12)
    assert np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max() <= 0.01 + 1e-12
    assert np.all(parent == 0)


def test_spheres_are_deterministic_and_tight_enough():
    """Same mesh, same spheres; and the balls stick out of the mesh by centimetres, not decimetres."""
    g = GEO.names.index("panda_link7_0")
    a = sp.mesh_spheres(GEO.vertices[g], GEO.faces[g])
    b = sp.mesh_spheres(GEO.vertices[g], GEO.faces[g])
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    rng = np.random.default_rng(1)
    u = rng.standard_normal((300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    excess = (a[0] @ u.T + a[1][:, None]).max(axis=0) - (np.asarray(GEO.vertices[g]) @ u.T).max(axis=0)
    assert 0 <= excess.min() and excess.max() < 0.03


@pytest.mark.slow
def test_cached_model_equals_a_fresh_build(model, tmp_path, monkeypatch):
    fresh = sp._build(GEO)
    np.testing.assert_array_equal(fresh.centres, model.centres)
    np.testing.assert_array_equal(fresh.radii, model.radii)
    # a cache file that no longer encloses the meshes is rebuilt, not used
    monkeypatch.setenv("DEEPMP_EDGE_CACHE", str(tmp_path))
    monkeypatch.setattr(sp, "PACKAGED", tmp_path / "absent.npz")
    path = tmp_path / f"spheres-{sp._geometry_key(GEO)[:24]}.npz"
    sp.save(fresh, GEO, path)
    with np.load(path) as z:
        data = dict(z)
    data["radii"] = data["radii"] * 0.5
    np.savez(path, **data)
    sp._sphere_model.cache_clear()
    try:
        again = sp.sphere_model(GEO)
        np.testing.assert_array_equal(again.radii, fresh.radii)
        assert sp._load(path, sp._geometry_key(GEO), GEO) is not None  # and the rebuilt one was written
    finally:
        sp._sphere_model.cache_clear()


def test_batched_forward_kinematics_matches_pinocchio():
    import pinocchio as pin

    panda = load_panda()
    data = panda.model.createData()
    lim = panda.limits
    q = np.random.default_rng(2).uniform(lim.lower, lim.upper, (50, 7))
    poses = joint_poses(q)
    for k in range(len(q)):
        pin.forwardKinematics(panda.model, data, q[k])
        for j in range(1, 8):
            np.testing.assert_allclose(poses[k, j], data.oMi[j].homogeneous, atol=1e-12)


def test_height_bound_covers_the_phantom_and_its_height_field(scene):
    hb = st.height_bound(scene)
    rng = np.random.default_rng(3)
    # every point of every triangle, and the scene's interpolated surface, lies under the bound
    tri = scene.phantom_vertices[scene.phantom_faces]
    u = rng.random((5000, 2))
    u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
    fi = rng.integers(0, len(tri), 5000)
    p = tri[fi, 0] + u[:, :1] * (tri[fi, 1] - tri[fi, 0]) + u[:, 1:] * (tri[fi, 2] - tri[fi, 0])
    half = rng.uniform(0.0, 0.01, (5000, 1))
    assert np.all(hb.max_over(p[:, :2] - half, p[:, :2] + half) >= p[:, 2] - 1e-12)
    xy = DOME_CENTRE + rng.uniform(-0.09, 0.09, (5000, 2))
    h = scene.surface_height(xy)
    on = h > scene.table_height  # off the phantom the table is the table check's business
    assert on.mean() > 0.3 and np.all(hb.max_over(xy[on], xy[on]) >= h[on] - 1e-12)
    # and the range maximum is the brute-force maximum over the covered cells
    lo = DOME_CENTRE + rng.uniform(-0.12, 0.12, (500, 2))
    hi = lo + rng.uniform(0, 0.08, (500, 2))
    got = hb.max_over(lo, hi)
    base = hb.table[0][0]
    i0 = np.floor((lo - hb.origin) / hb.res).astype(int)
    i1 = np.floor((hi - hb.origin) / hb.res).astype(int)
    for n in range(len(lo)):
        a, b = np.maximum(i0[n], 0), np.minimum(i1[n], np.array(hb.shape) - 1)
        ref = base[a[0]:b[0] + 1, a[1]:b[1] + 1].max() if np.all(b >= a) else -np.inf
        assert got[n] == ref


def _random_poses(n: int, seed: int) -> np.ndarray:
    """Configurations near the dome (around contact poses) and near the table."""
    rng = np.random.default_rng(seed)
    near_dome = [contact_pose(0.002, dx) for dx in (-0.02, 0.0, 0.04)]
    near_table = [inverse_kinematics(np.array([0.35, 0.25, h]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME)
                  for h in (0.005, 0.03)]
    base = np.array(near_dome + near_table)
    q = base[rng.integers(0, len(base), n)] + rng.normal(0, 0.08, (n, 7))
    lim = load_panda().limits
    return np.clip(q, lim.lower, lim.upper)


def test_tier_one_never_clears_what_the_meshes_refuse(scene, model):
    """Randomised poses near the table and the dome: every tier-one bound is a lower bound of the
    mesh measure (exact vertex height, fcl distance, fcl collision), so a pose tier one clears is
    one the mesh check accepts."""
    q = _random_poses(120, seed=4)
    poses = joint_poses(q)
    ng = len(GEO.names)
    reach_ = 0.05
    b = sphere_bounds(poses, scene, GEO, model, np.full(ng, 0.05), np.full(ng, reach_), reach_)
    verts = posed_vertices(GEO, poses)
    counts = np.array([len(v) for v in GEO.vertices])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    exact_low = np.minimum.reduceat(verts[:, :, 2], starts, axis=1)
    assert np.all(b.table <= exact_low + 1e-12)
    # a link with a vertex beneath the skin (inside the phantom: the mesh check refuses it) is
    # never cleared either
    flat = verts.reshape(-1, 3)
    below = (scene.depth(flat) > 0) & (scene.surface_height(flat[:, :2]) > scene.table_height)  # under the skin,
    below = below.reshape(verts.shape[:2])  # not under the table plane (the table check's business)
    below = np.logical_or.reduceat(below, starts, axis=1)  # [K, G]
    assert below.any() and np.all(b.phantom[below] <= 0.0)
    plain, _ = _fcl_robot(SAFETY.clearance_phantom, SAFETY.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    n_near = 0
    for k in range(len(q)):
        for g in range(ng):
            d = _distance(_place(plain[g], poses[k, GEO.joints[g]]), phantom)
            if d <= 0:  # fcl reports -1 for intersecting meshes
                d = 0.0
            n_near += d < 0.02
            assert b.phantom[k, g] <= d + 1e-9, (k, GEO.names[g], b.phantom[k, g], d)
        for p, (ga, gb) in enumerate(GEO.self_pairs):
            if b.self_pairs[k, p] > 0:
                assert not _collide(_place(plain[ga], poses[k, GEO.joints[ga]]),
                                    _place(plain[gb], poses[k, GEO.joints[gb]]))
    assert n_near > 50  # the draw does exercise near misses and contacts


def test_two_tiers_and_the_previous_filter_agree_on_refusals(scene):
    """The same trajectories through stage 3 with tier one on and with the previous filter: same
    verdicts, same refusal classes, same check names and failed checks."""
    w_ok = promp.trajectory_to_weights(reach(contact_pose(0.002)), RTP)
    w_deep = promp.trajectory_to_weights(reach(contact_pose(SAFETY.indentation_limit + 0.003)), RTP)
    low = inverse_kinematics(np.array([0.35, 0.25, 0.004]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME)
    w_table = promp.trajectory_to_weights(reach(low), RTP)
    for w, expect in ((w_ok, None), (w_deep, IndentationRefusal), (w_table, CollisionRefusal)):
        outcome = {}
        for tiers in ("spheres", "boxes"):
            rep = SafetyReport("rtp", SAFETY.to_dict())
            try:
                check_collisions(w, RTP, scene, "rtp", SAFETY, rep, tiers=tiers)
                outcome[tiers] = (None, [c.name for c in rep.checks], set())
            except (CollisionRefusal, IndentationRefusal) as exc:
                outcome[tiers] = (type(exc), [c.name for c in rep.checks], {c.name for c in rep.checks if not c.passed})
        assert outcome["spheres"] == outcome["boxes"]
        assert outcome["spheres"][0] is expect


def test_verify_broadphase_keeps_every_pair_coal_finds(scene):
    """Stage 6's own broadphase only drops pairs coal would not report: random configurations
    near the table and the dome, every pair coal reports colliding (with its margin) is kept."""
    import pinocchio as pin

    from deepmp_edge.safety import coal_model as vf

    panda = load_panda()
    gm, pairs, n_main, n_tact, lifted, _ = vf._geometry(scene, SAFETY)
    gd = pin.GeometryData(gm)
    for i, (_, _, margin, _) in enumerate(pairs):
        gd.collisionRequests[i].security_margin = margin
    margins = np.array([gd.collisionRequests[i].security_margin for i in range(len(gm.collisionPairs))])
    data = panda.model.createData()
    q = _random_poses(60, seed=5)
    oMi, lift = np.empty((len(q), 8, 4, 4)), np.empty((len(q), 3))
    for n in range(len(q)):
        pin.forwardKinematics(panda.model, data, q[n])
        oMi[n] = [data.oMi[j].homogeneous for j in range(8)]
        lift[n] = -SAFETY.indentation_limit * pin.updateFramePlacement(panda.model, data, panda.contact_frame).rotation[:, 2]
    near = vf._broadphase(gm, scene, oMi, lift, list(lifted), margins)
    hits = 0
    for n in range(len(q)):
        pin.forwardKinematics(panda.model, data, q[n])
        pin.updateGeometryPlacements(panda.model, data, gm, gd)
        for g in lifted:
            gd.oMg[g] = pin.SE3(np.eye(3), lift[n]) * gd.oMg[g]
        pin.computeCollisions(gm, gd, False)
        for i in range(len(gm.collisionPairs)):
            if gd.collisionResults[i].isCollision():
                hits += 1
                assert near[n, i], (n, i)
    assert hits > 20 and near.mean() < 0.5  # it is exercised, and it does drop pairs


def test_the_packaged_model_is_for_these_meshes(model):
    """The shipped sphere file matches the meshes' key and holds every vertex (so a first plan
    on a fresh machine loads it instead of building); the slow test rebuilds it and compares."""
    packaged = sp._load(sp.PACKAGED, sp._geometry_key(GEO), GEO)
    assert packaged is not None
    np.testing.assert_array_equal(packaged.radii, model.radii)


def test_tier_one_on_demand_never_clears_what_the_meshes_refuse(scene, model):
    """Stage 3's own calls into tier one: the ball/box level and the on-demand sphere level at
    each geometry's decision reach (its clearance plus the margin) are lower bounds of the fcl
    distance, and the ball/box table height of the exact lowest vertex, at random poses near
    the dome and the table."""
    from deepmp_edge.safety.sphere_tier import TierOne

    q = _random_poses(120, seed=7)
    poses = joint_poses(q)
    tier = TierOne(poses, scene, GEO, model)
    verts = posed_vertices(GEO, poses)
    counts = np.array([len(v) for v in GEO.vertices])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    exact_low = np.minimum.reduceat(verts[:, :, 2], starts, axis=1)
    plain, _ = _fcl_robot(SAFETY.clearance_phantom, SAFETY.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    cleared = 0
    for g in range(len(GEO.names)):
        assert np.all(tier.table_ball(g) <= exact_low[:, g] + 1e-12)
        thr = {"tool": SAFETY.clearance_phantom_tool, "tactile": 0.0}.get(GEO.groups[g], SAFETY.clearance_phantom)
        thr += sp.SPHERE_MARGIN
        b = tier.phantom(g, thr)
        for k in range(len(q)):
            d = max(_distance(_place(plain[g], poses[k, GEO.joints[g]]), phantom), 0.0)
            assert min(b[k], thr) <= d + 1e-9, (k, GEO.names[g], b[k], d)
            cleared += b[k] >= thr
    assert cleared > 100  # and it does clear poses


def test_check_grid_travel_bounds_every_vertex_displacement(scene):
    """The travel bound stage 3 carries proven clearances with: between consecutive check poses
    no mesh vertex moves farther than the bound says (reach and a press-and-slide path; checked
    on every vertex and on 8 extra phases inside each step)."""
    from deepmp_edge.safety.check_grid import check_grid

    for w, cfg in ((promp.trajectory_to_weights(reach(contact_pose(0.002)), RTP), RTP),
                   (promp.trajectory_to_weights(reach(contact_pose(0.002, 0.03)), RTP), RTP)):
        phases, q, poses, travel = check_grid(w, cfg, GEO, scene, SAFETY)
        sub = np.linspace(0, 1, 9)
        z = (phases[:-1, None] + sub[None] * np.diff(phases)[:, None]).ravel()  # [(K-1) * 9]
        v = posed_vertices(GEO, joint_poses(promp.weights_to_trajectory(w, cfg, z=z))).reshape(len(phases) - 1, 9, -1, 3)
        moved = np.linalg.norm(v - v[:, :1], axis=3).max(axis=(1, 2))  # [K-1] from each check pose
        step = np.diff(travel)
        assert np.all(moved <= step + 1e-12), float((moved - step).max())
        assert np.median(moved / step) > 0.05  # not vacuous
