"""Issue 12's faster stage-3 parts decide what the previous ones decided: the table rule's
minimum is the exact lowest vertex over every check pose, one fcl placement serves every copy
of a geometry, and the carried-forward clearance stops at the same candidate."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, inverse_kinematics, load_panda
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety.check_grid import check_grid
from deepmp_edge.safety.clearance_rules import LADDER, _next_check, table_rule
from deepmp_edge.safety.findings import Findings
from deepmp_edge.safety.mesh_tier import _collide, _fcl_phantom, _fcl_robot, _lowest, _place, _placement, _posed, _put
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.sphere_tier import TierOne
from deepmp_edge.safety.spheres import sphere_model
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach

GEO = robot_geometry()
SAFETY = SafetyConfig.load()
RTP = promp.ProMPConfig.for_task("rtp")


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _low_reach() -> np.ndarray:
    """A reach that dips its hand towards the table on the way (some links within the clearance)."""
    lim = load_panda().limits
    low = inverse_kinematics(np.array([0.35, 0.25, 0.012]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME)
    q = reach(contact_pose(0.002)).copy()
    bump = np.sin(np.pi * promp.phase(len(q)))[:, None] ** 2
    return np.clip(q + bump * (low - q[len(q) // 2]), lim.lower, lim.upper)


@pytest.mark.parametrize("traj", ["reach", "low"])
def test_table_rule_reports_the_exact_minimum_over_every_pose(scene, traj):
    q = reach(contact_pose(0.002)) if traj == "reach" else _low_reach()
    w = promp.trajectory_to_weights(q, RTP)
    phases, qk, poses, _ = check_grid(w, RTP, GEO, scene, SAFETY)
    groups = np.array(GEO.groups)
    limit = np.where(groups == "arm", SAFETY.clearance_table, SAFETY.clearance_table_tool)
    found = Findings(phases)
    links = sorted(set(GEO.links), key=GEO.links.index)
    table_rule(found, GEO, poses, scene, TierOne(poses, scene, GEO, sphere_model(GEO)), limit, links, {"table": 0})
    checks = {c.name: c for c in found.checks}
    seen_violation = False
    for link in links:
        gs = [g for g in range(len(GEO.names)) if GEO.links[g] == link]
        if groups[gs[0]] == "base":
            continue
        exact = np.min([_lowest(GEO, g, poses) for g in gs], axis=0) - scene.table_height  # every pose
        c = checks[f"collision.table.{link}"]
        assert c.value == exact.min()
        assert c.passed == bool(np.all(exact >= limit[gs[0]]))
        seen_violation |= not c.passed
    assert seen_violation == (traj == "low")  # the low reach is refused on the table, the plain one is not
    assert bool(found.refusals) == (traj == "low")


def test_one_placement_places_every_copy_as_its_own_would(scene):
    plain, inflated = _fcl_robot(SAFETY.clearance_phantom, SAFETY.clearance_phantom_tool)
    ladder = [_fcl_robot(SAFETY.clearance_phantom + d, SAFETY.clearance_phantom_tool + d)[1] for d in LADDER]
    phantom = _fcl_phantom(scene)
    rng = np.random.default_rng(2)
    q = np.array([contact_pose(0.002, dx) for dx in (-0.02, 0.0, 0.04)])
    q = np.repeat(q, 8, axis=0) + rng.normal(0, 0.03, (24, 7))
    poses = joint_poses(q)
    hits = 0
    for k in range(len(q)):
        for g in range(len(GEO.names)):
            tf = _placement(plain[g], poses[k, GEO.joints[g]])
            for copies in [plain, inflated] + ladder:
                shared = _collide(_put(copies[g], tf), phantom)
                own = _collide(_place(copies[g], poses[k, GEO.joints[g]]), phantom)
                assert shared == own
                hits += shared
    assert hits > 0


def _next_check_reference(verts, inside, i, margin):
    """One window over every later candidate."""
    disp = np.sqrt(((verts[i + 1:] - verts[i]) ** 2).sum(axis=2)).max(axis=1)
    stop = np.flatnonzero((disp >= margin) | inside[i + 1:])
    return i + 1 + int(stop[0]) if len(stop) else len(verts)


def test_growing_windows_stop_at_the_first_uncovered_candidate(scene):
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), RTP)
    _, _, poses, _ = check_grid(w, RTP, GEO, scene, SAFETY)
    g = GEO.names.index("panda_hand_0")
    verts = _posed(GEO, g, poses)
    rng = np.random.default_rng(5)
    inside = rng.random(len(verts)) < 0.01
    for i in rng.integers(0, len(verts) - 1, 40):
        for margin in (0.0, 1e-4, 0.002, 0.008, 0.05, 10.0):
            assert _next_check(verts, inside, int(i), margin) == _next_check_reference(verts, inside, int(i), margin)
