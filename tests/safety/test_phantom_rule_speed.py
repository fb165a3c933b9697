"""Stage 3's phantom rule made cheaper: the batched tier-one bounds are the per-geometry ones to
the bit, the height bound's lookup is the brute-force maximum, and the rule's verdicts are the
mesh check's (fcl distance and the inside test at every pose), never more lenient."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety.clearance_rules import REPORT_DISTANCE_RANGE, _next_check, phantom_rule
from deepmp_edge.safety.findings import Findings
from deepmp_edge.safety.mesh_tier import _distance, _fcl_phantom, _fcl_robot, _place, _posed
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.sphere_tier import TierOne, height_bound, phantom_gap
from deepmp_edge.safety.spheres import SPHERE_MARGIN, sphere_model
from deepmp_edge.sim.dome import contact_pose, dome_mesh

GEO = robot_geometry()
MODEL = sphere_model(GEO)
SAFETY = SafetyConfig.load()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _poses_near_the_dome(n: int, seed: int, spread: float = 0.08) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = np.array([contact_pose(0.002, dx) for dx in (-0.02, 0.0, 0.04)] + [HOME])
    lim = load_panda().limits
    q = base[rng.integers(0, len(base), n)] + rng.normal(0.0, spread, (n, 7))
    return np.clip(q, lim.lower, lim.upper)


def _ball_reference(tier: TierOne, g: int, reach: float) -> np.ndarray:
    """The per-geometry ball bound as it was computed before the batching (the reference)."""
    c, r = tier.ball_centres[:, g], tier.ball_radii[g]
    plo, phi_ = tier.scene.phantom_bounds
    lo = np.maximum(c - r, tier.box_centres[:, g] - tier.box_halves[:, g])
    hi = np.minimum(c + r, tier.box_centres[:, g] + tier.box_halves[:, g])
    out = np.maximum(np.maximum(plo - hi, lo - phi_), 0.0).max(axis=1)
    ks = np.flatnonzero(out < reach)
    out[ks] = np.maximum(phantom_gap(tier.hb, c[ks], r, reach), out[ks])
    return out


def test_batched_phantom_bounds_equal_the_per_geometry_ones(scene):
    poses = joint_poses(_poses_near_the_dome(60, seed=3))
    tier = TierOne(poses, scene, GEO, MODEL)
    gs = np.flatnonzero(np.array(GEO.groups) != "tactile")
    reach = np.where(np.array(GEO.groups)[gs] == "tool", 0.006, 0.022)
    balls = tier.phantom_balls(gs, reach)
    full = tier.phantoms(gs, reach)
    refined = 0
    for col, g in enumerate(gs):
        ref = _ball_reference(tier, int(g), float(reach[col]))
        np.testing.assert_array_equal(balls[:, col], ref)
        ks = np.flatnonzero(ref < reach[col])
        if len(ks):
            ref[ks] = tier.phantom_spheres(int(g), ks, float(reach[col]))
        np.testing.assert_array_equal(full[:, col], ref)
        refined += len(ks)
    assert refined > 20  # the sphere level was reached


def test_height_bound_lookup_is_the_maximum_over_the_cells(scene):
    hb = height_bound(scene)
    cells = hb.table[0][0]  # per-cell bounds
    rng = np.random.default_rng(5)
    nx, ny = hb.shape
    lo = hb.origin + rng.uniform(-0.2, 1.1, (400, 2)) * np.array([nx, ny]) * hb.res
    hi = lo + rng.uniform(0.0, 0.6, (400, 2)) * np.array([nx, ny]) * hb.res
    got = hb.max_over(lo, hi)
    i0 = np.floor((lo - hb.origin) / hb.res).astype(int)
    i1 = np.floor((hi - hb.origin) / hb.res).astype(int)
    for p in range(len(lo)):
        a0, b0 = np.maximum(i0[p], 0)
        a1, b1 = np.minimum(i1[p], [nx - 1, ny - 1])
        want = cells[a0:a1 + 1, b0:b1 + 1].max() if a0 <= a1 and b0 <= b1 else -np.inf
        assert got[p] == want, p
    assert np.isfinite(got).mean() > 0.3 and np.isinf(got).any()  # both kinds drawn


def test_a_proof_without_room_to_spare_covers_only_its_own_pose():
    rng = np.random.default_rng(2)
    verts = rng.normal(size=(9, 5, 3))
    verts[4] = verts[3]  # a pose that did not move at all is still checked
    inside = np.zeros(9, dtype=bool)
    for i in range(9):
        assert _next_check(verts, inside, i, 0.0) == i + 1
    assert _next_check(verts, inside, 3, 1e-9) == 5


@pytest.mark.parametrize("seed", [11, 12])
def test_phantom_rule_refuses_exactly_what_the_mesh_check_refuses(scene, seed):
    """At random poses near and in the dome the rule's verdict per link is the mesh check's:
    fcl distance of the true geometry below its clearance, or a vertex below the surface, at any
    pose (the first such pose is the one named); tier one and the carried proofs only skip work."""
    q = _poses_near_the_dome(40, seed, spread=0.05)
    poses = joint_poses(q)
    groups = np.array(GEO.groups)
    clear = np.where(groups == "tool", SAFETY.clearance_phantom_tool, SAFETY.clearance_phantom)
    clear = np.where(groups == "tactile", 0.0, clear)
    reach = max(0.05, float(clear.max()) + SPHERE_MARGIN)
    links = sorted(set(GEO.links), key=GEO.links.index)
    found = Findings(np.linspace(0.0, 1.0, len(q)))
    phantom_rule(found, GEO, poses, scene, TierOne(poses, scene, GEO, MODEL), clear, reach, links, SAFETY,
                 {"phantom": 0})
    checks = {c.name: c for c in found.checks}
    plain, _ = _fcl_robot(SAFETY.clearance_phantom, SAFETY.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    refused = 0
    for link in links:
        gs = [g for g in range(len(GEO.names)) if GEO.links[g] == link and groups[g] != "tactile"]
        if not gs:
            continue
        bad = np.zeros(len(q), dtype=bool)
        true_min = np.inf
        for g in gs:
            d = np.array([_distance(_place(plain[g], poses[k, GEO.joints[g]]), phantom) for k in range(len(q))])
            v = _posed(GEO, g, poses).reshape(-1, 3)
            skin = scene.surface_height(v[:, :2])  # a vertex under the phantom's skin (not the table's)
            inside = ((skin - v[:, 2] > 0) & (skin > scene.table_height)).reshape(len(q), -1).any(axis=1)
            bad |= (d < clear[g]) | inside
            true_min = min(true_min, float(np.where(inside, 0.0, d).min()))
        c = checks[f"collision.phantom.{link}"]
        assert c.passed == (not bad.any()), (link, c)
        if bad.any():
            refused += 1
            assert f"check {int(np.flatnonzero(bad)[0])} " in c.detail, (link, c.detail)
        elif true_min < REPORT_DISTANCE_RANGE:  # near: an fcl distance of the true geometry at some pose
            assert c.value >= true_min - 1e-9, (link, c.value, true_min)
    assert refused >= 1 and refused < len(checks)  # both verdicts drawn


def test_table_rule_reports_the_exact_lowest_height_and_first_violation():
    """The table rule computes exact heights only where its bounds need them; its value per link
    is still the exact minimum over every pose, and its verdict and first pose the brute force's."""
    from deepmp_edge.safety.clearance_rules import table_rule
    from deepmp_edge.safety.mesh_tier import _lowest

    rng = np.random.default_rng(8)
    q = np.clip(HOME + rng.normal(0.0, 0.25, (150, 7)), load_panda().limits.lower, load_panda().limits.upper)
    q[60:80, 1] += 0.6  # a stretch reaching down towards the table
    poses = joint_poses(q)
    scene = Scene(0.12, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))  # a raised table: some links pass below
    groups = np.array(GEO.groups)
    limit = np.where(groups == "arm", SAFETY.clearance_table, SAFETY.clearance_table_tool)
    links = sorted(set(GEO.links), key=GEO.links.index)
    found = Findings(np.linspace(0.0, 1.0, len(q)))
    table_rule(found, GEO, poses, scene, TierOne(poses, scene, GEO, MODEL), limit, links, {"table": 0})
    checks = {c.name: c for c in found.checks}
    verdicts = set()
    for link in links:
        gs = [g for g in range(len(GEO.names)) if GEO.links[g] == link]
        if groups[gs[0]] == "base":
            continue
        h = np.min([_lowest(GEO, g, poses) for g in gs], axis=0) - scene.table_height  # every pose exactly
        c = checks[f"collision.table.{link}"]
        assert c.value == h.min(), link
        assert c.passed == bool((h >= limit[gs[0]]).all())
        if not c.passed:
            assert f"check {int(np.flatnonzero(h < limit[gs[0]])[0])} " in c.detail
        verdicts.add(c.passed)
    assert verdicts == {True, False}
