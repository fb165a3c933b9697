"""tactile_bounds (the contact rules' depths, settling hovering poses by bounds) against the
exact normal depths and against the reference path (tactile_depths with ``far``): every pose
it does not make exact is on the same side of every threshold the rules and stage 4 apply (0,
the indentation limit, -approach_distance) as the exact value, its bound is never below the
exact value, and contact_rules gives the same checks, refusals and near poses with either, on
random finger poses hovering over, touching and pressing into the dome."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety.check_grid import check_grid
from deepmp_edge.safety.collision import _AtPoses
from deepmp_edge.safety.contact_rules import contact_rules, exact_max, tactile_bounds, tactile_depths
from deepmp_edge.safety.findings import Findings
from deepmp_edge.safety.mesh_tier import _transform
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.sphere_tier import TierOne
from deepmp_edge.safety.spheres import sphere_model
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach

GEO = robot_geometry()
CONFIG = SafetyConfig.load()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _finger_points(q: np.ndarray) -> np.ndarray:
    tg = np.flatnonzero(np.array(GEO.groups) == "tactile")
    local = np.concatenate([GEO.vertices[g] for g in tg] + [GEO.contact_point[None]])
    return _transform(joint_poses(q)[:, 7], local)  # [K, n + 1, 3]


@pytest.fixture(scope="module")
def base_poses():
    """Finger poses from 60 mm above the dome to 6 mm into it, across it (30 IK solutions)."""
    return np.array([contact_pose(p, dx) for p in np.linspace(-0.06, 0.006, 10) for dx in (-0.02, 0.0, 0.02)])


def _random_poses(base: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random base poses, most of them moved by a few degrees per joint (tilted, shifted)."""
    q = base[rng.integers(0, len(base), n)]
    return q + rng.normal(0.0, 0.03, q.shape) * (rng.random((n, 1)) < 0.7)


def test_bounds_keep_every_threshold_of_the_exact_depths(scene, base_poses):
    rng = np.random.default_rng(21)
    far = CONFIG.approach_distance
    settled_total = 0
    for _ in range(4):
        pts = _finger_points(_random_poses(base_poses, rng, 150))
        brute = scene.normal_depth(pts.reshape(-1, 3)).reshape(pts.shape[:2])
        truth = brute.max(axis=1)
        deepest, contact, exact = tactile_bounds(scene, pts, far)
        np.testing.assert_array_equal(contact, brute[:, -1])
        np.testing.assert_array_equal(deepest[exact], truth[exact])
        b, t = deepest[~exact], truth[~exact]
        assert np.all(t <= b) and np.all(b < 0.0)  # an upper bound, below the surface
        for thr in (0.0, CONFIG.indentation_limit, -far):  # the same side of every threshold
            np.testing.assert_array_equal(b > thr, t > thr)
        # the reference path's exact poses include every pose exact here
        ref_deepest, ref_contact, ref_exact = tactile_depths(scene, pts, far=far)
        assert np.all(ref_exact[exact])
        np.testing.assert_array_equal(ref_contact, contact)
        settled_total += int((ref_exact & ~exact).sum())
        # every maximum exact, whichever poses
        for mask in [np.ones(len(truth), bool), ~exact] + [rng.random(len(truth)) < 0.3 for _ in range(3)]:
            d, e = deepest.copy(), exact.copy()
            assert exact_max(scene, pts, d, e, mask) == (truth[mask].max() if mask.any() else -np.inf)
    assert settled_total >= 50  # the settling does occur on such poses


@pytest.mark.parametrize("task", ["rtp", "transfer", "wpp"])
def test_contact_rules_give_the_reference_checks(scene, task):
    """contact_rules with tactile_bounds and with the reference tactile_depths(far): the same
    checks (names, values, limits, verdicts, details), refusals and near poses, on ProMP curves
    from random weights around the dome reach (hovering, touching early, pressing)."""
    rng = np.random.default_rng({"rtp": 1, "transfer": 2, "wpp": 3}[task])
    cfg = promp.ProMPConfig.for_task("rtp")
    model = sphere_model(GEO)
    base = promp.trajectory_to_weights(reach(contact_pose(0.002)), cfg)
    differ_exact = 0
    for i in range(6):
        w = base + rng.normal(0.0, 0.03 * (i % 3), base.shape)
        phases, q, poses, _ = check_grid(w, cfg, GEO, scene, CONFIG)
        tier = _AtPoses(poses, lambda p, g=None: TierOne(p, scene, GEO, model, g))
        out = {}
        for name, fn in (("new", None), ("ref", lambda s, p, far: tactile_depths(s, p, far=far))):
            found = Findings(phases)
            gap = contact_rules(found, GEO, poses, q, scene, tier, task, CONFIG, bounds=fn)
            out[name] = (found, gap)
        (fn_, gn), (fr, gr) = out["new"], out["ref"]
        assert fn_.checks == fr.checks and len(fr.checks) >= 2  # names, values, limits, verdicts, details
        assert fn_.refusals == fr.refusals
        np.testing.assert_array_equal(gn < CONFIG.approach_distance, gr < CONFIG.approach_distance)
        differ_exact += int((gn != gr).sum())
    if task != "wpp":
        assert differ_exact > 0  # some poses were settled by their bounds
