"""Stage 3's clearance rules on a subset of the check poses, tier one for chosen geometries and
poses, and the early-touch rule's carried no-touch proof: each the same decision as the
exhaustive version it replaces (or, for the clearance subset, within the step it guarantees)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety import SafetyConfig, Scene, make_safe
from deepmp_edge.safety.check_grid import check_grid, clearance_poses
from deepmp_edge.safety.clearance_rules import phantom_rule, table_rule
from deepmp_edge.safety.contact_rules import _first_touch, _grown_tactile
from deepmp_edge.safety.findings import Findings
from deepmp_edge.safety.mesh_tier import _collide, _fcl_phantom, _fcl_robot, _place, _transform
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.sphere_tier import TierOne
from deepmp_edge.safety.spheres import SPHERE_MARGIN, sphere_model
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach

GEO = robot_geometry()
MODEL = sphere_model(GEO)
CFG = SafetyConfig()
RTP = promp.ProMPConfig.for_task("rtp")
GROUPS = np.array(GEO.groups)
TACTILE = np.flatnonzero(GROUPS == "tactile")


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


@pytest.mark.parametrize("seed", range(5))
def test_clearance_poses_keep_every_step_within_the_bound_and_are_greedy(seed):
    rng = np.random.default_rng(seed)
    moves = rng.choice([0.0002, 0.001, 0.004, 0.007], size=400) * rng.uniform(0.5, 1.0, 400)
    travel = np.concatenate([[0.0], np.cumsum(moves)])
    step = 0.005
    sub = clearance_poses(travel, step)
    assert sub[0] == 0 and sub[-1] == len(travel) - 1 and np.all(np.diff(sub) > 0)
    gaps = travel[sub[1:]] - travel[sub[:-1]]
    adjacent = np.diff(sub) == 1
    assert np.all((gaps <= step) | adjacent)  # within the step, or two poses already farther apart
    # greedy: the pose after each chosen next one would break the step
    nxt = sub[1:-1] + 1
    assert np.all(travel[nxt] - travel[sub[:-2]] > step)
    assert len(sub) < 0.7 * len(travel)  # it does drop poses
    assert clearance_poses(travel[:2], step).tolist() == [0, 1]


def test_the_clearance_subset_moves_no_point_more_than_the_check_step(scene):
    """On the dome reach: between two consecutive poses of the subset, no vertex of any
    geometry moves more than ``check_step`` (measured on the posed vertices), while the subset
    is much smaller than the grid the contact rules use near the skin."""
    w = promp.trajectory_to_weights(reach(contact_pose(0.002)), RTP)
    phases, q, poses, travel = check_grid(w, RTP, GEO, scene, CFG)
    sub = clearance_poses(travel, CFG.check_step)
    assert len(sub) < 0.8 * len(phases)
    for g in range(len(GEO.names)):
        v = _transform(poses[sub, GEO.joints[g]], GEO.vertices[g])  # [S, n, 3]
        disp = np.linalg.norm(np.diff(v, axis=0), axis=2).max()
        assert disp <= CFG.check_step + 1e-12, (GEO.names[g], disp)


def test_clearance_rules_on_the_subset_agree_with_the_whole_grid(scene):
    """The table and phantom rules at the subset: the same pass/fail per link, and each value
    at least the whole grid's and within ``check_step`` of it (a minimum over fewer poses)."""
    cases = [contact_pose(0.002), contact_pose(-0.005, 0.03), contact_pose(0.001, -0.02)]
    limits_t = np.where(GROUPS == "arm", CFG.clearance_table, CFG.clearance_table_tool)
    clear = np.where(GROUPS == "tool", CFG.clearance_phantom_tool, CFG.clearance_phantom)
    clear = np.where(GROUPS == "tactile", 0.0, clear)
    links = sorted(set(GEO.links), key=GEO.links.index)
    for end in cases:
        w = promp.trajectory_to_weights(reach(end), RTP)
        phases, q, poses, travel = check_grid(w, RTP, GEO, scene, CFG)
        sub = clearance_poses(travel, CFG.check_step)
        out = []
        for p in (poses, poses[sub]):
            f = Findings(phases)
            tier = TierOne(p, scene, GEO, MODEL)
            table_rule(f, GEO, p, scene, tier, limits_t, links, {"table": 0})
            phantom_rule(f, GEO, p, scene, tier, clear, 0.05, links, CFG, {"phantom": 0})
            out.append({c.name: c for c in f.checks})
        full, part = out
        assert list(full) == list(part)
        for name, c in full.items():
            assert part[name].passed == c.passed, name
            assert c.value - 1e-12 <= part[name].value <= c.value + CFG.check_step, (name, c.value, part[name].value)


def test_tier_one_for_chosen_geometries_and_poses_gives_the_same_bounds(scene):
    lim = load_panda().limits
    rng = np.random.default_rng(11)
    q = np.clip(np.array([contact_pose(0.002)] * 40) + rng.normal(0, 0.05, (40, 7)), lim.lower, lim.upper)
    poses = joint_poses(q)
    full = TierOne(poses, scene, GEO, MODEL)
    ks = np.array([1, 5, 6, 20, 39])
    part = full.subset(ks, TACTILE)
    for g in TACTILE:
        np.testing.assert_array_equal(part.phantom(int(g), 2 * SPHERE_MARGIN), full.phantom(int(g), 2 * SPHERE_MARGIN)[ks])
        np.testing.assert_array_equal(part.table_ball(int(g)), full.table_ball(int(g))[ks])
    other = int(np.flatnonzero(GROUPS == "arm")[0])
    with pytest.raises(ValueError, match="outside the posed"):
        part.phantom(other, 0.01)
    with pytest.raises(ValueError, match="outside the posed"):
        part.self_pairs(SPHERE_MARGIN)


def test_the_carried_early_touch_check_finds_the_first_touch_fcl_finds(scene):
    """Joint-7 poses sweeping the tactile finger down onto the dome and back: the first touching
    pose of each tactile box is the one fcl finds pose by pose, and none where none touches."""
    plain, _ = _fcl_robot(CFG.clearance_phantom, CFG.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    grown = _grown_tactile(tuple(int(g) for g in TACTILE))
    rng = np.random.default_rng(5)
    for trial in range(4):
        depth = np.concatenate([np.linspace(-0.03, rng.uniform(-0.004, 0.004), 60),
                                np.linspace(0.0, -0.03, 30)])
        dx = rng.uniform(-0.03, 0.03)
        at = joint_poses(np.array([contact_pose(d, dx) for d in depth]))[:, 7]
        for g in TACTILE:
            brute = [i for i in range(len(at)) if _collide(_place(plain[g], at[i]), phantom)]
            got = _first_touch(plain[g], grown[int(g)], GEO.vertices[g], at, phantom)
            assert got == (brute[0] if brute else None), (trial, GEO.names[g])


def test_a_transfer_touching_in_its_middle_is_still_refused(scene):
    """A 'transfer' that dips into the skin half-way (outside its contact windows) is refused
    as an early touch; the same path staying 10 mm above is accepted."""
    up, down = contact_pose(-0.01), contact_pose(0.003)
    a, b = contact_pose(-0.01, -0.02), contact_pose(-0.01, 0.02)
    for mid, refused in ((down, True), (up, False)):
        path = np.concatenate([np.linspace(a, mid, 40), np.linspace(mid, b, 40)[1:]])
        w = promp.trajectory_to_weights(path, RTP)
        if refused:
            with pytest.raises(Exception, match="outside the contact window"):
                make_safe(w, path[0], scene, "transfer", CFG, RTP)
        else:
            try:
                make_safe(w, path[0], scene, "transfer", CFG, RTP)
            except Exception as exc:  # any refusal but the early touch is not this test's concern
                assert "outside the contact window" not in str(exc)
