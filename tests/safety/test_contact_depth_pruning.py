"""The tactile finger's depths with the pruned lookups are Scene.normal_depth's to the bit, on
finger-shaped point sets pressing into, resting on and hovering over the dome (where the pruning
skips most points), and the written-out reductions equal numpy's."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.safety import Scene
from deepmp_edge.safety.contact_rules import tactile_depths
from deepmp_edge.safety.mesh_tier import _transform
from deepmp_edge.safety.robot_geometry import joint_poses, max3, max_rows, min_rows, robot_geometry
from deepmp_edge.safety.sphere_tier import height_bound
from deepmp_edge.sim.dome import contact_pose, dome_mesh

GEO = robot_geometry()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _finger_points(q: np.ndarray) -> np.ndarray:
    tg = np.flatnonzero(np.array(GEO.groups) == "tactile")
    local = np.concatenate([GEO.vertices[g] for g in tg] + [GEO.contact_point[None]])
    return _transform(joint_poses(q)[:, 7], local)  # [K, n + 1, 3]


def test_pruned_depths_are_the_normal_depths_of_every_point(scene):
    rng = np.random.default_rng(7)
    q = np.array([contact_pose(p, dx) for p in (-0.02, -0.004, 0.0, 0.002, 0.006) for dx in (-0.02, 0.0, 0.02)])
    q = np.concatenate([q, q[rng.integers(0, len(q), 60)] + rng.normal(0, 0.01, (60, 7))])
    pts = _finger_points(q)
    brute = scene.normal_depth(pts.reshape(-1, 3)).reshape(pts.shape[:2])
    deepest, contact = tactile_depths(scene, pts)
    np.testing.assert_array_equal(deepest, brute.max(axis=1))
    np.testing.assert_array_equal(contact, brute[:, -1])
    pressing = brute[:, -1] > 0
    assert pressing.mean() > 0.3 and (~pressing).mean() > 0.2


def test_the_pruning_bound_holds_over_the_finger_and_prunes_when_pressing(scene):
    """The height bound over each pose's footprint is above the surface at every finger point
    (so a pruned point is never the deepest), and pressing poses keep only a few points."""
    q = np.array([contact_pose(p, dx) for p in (0.002, 0.005) for dx in (-0.02, 0.0, 0.02)])
    pts = _finger_points(q)
    hb = height_bound(scene)
    x, y = pts[..., 0], pts[..., 1]
    top = np.maximum(hb.max_in(x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)), scene.table_height)
    surf = scene.surface_height(pts.reshape(-1, 3)[:, :2]).reshape(pts.shape[:2])
    assert np.all(surf <= top[:, None])
    low = scene.depth(pts[:, -1])
    kept = (top[:, None] - pts[..., 2] >= low[:, None]).sum(axis=1)
    assert np.all(low > 0) and np.median(kept) < 0.5 * pts.shape[1]


def test_written_out_reductions_equal_numpys():
    rng = np.random.default_rng(3)
    for shape in ((40, 1, 3), (40, 5, 3), (7, 12, 3), (30, 13, 3), (9, 41, 2)):
        a = rng.normal(size=shape)
        a[0, 0, 0] = np.nan
        np.testing.assert_array_equal(min_rows(a), a.min(axis=1))
        np.testing.assert_array_equal(max_rows(a), a.max(axis=1))
    b = rng.normal(size=(6, 5, 3))
    b[1, 2, 1] = np.nan
    np.testing.assert_array_equal(max3(b), b.max(axis=-1))


def test_far_poses_get_a_bound_and_every_maximum_stays_exact(scene):
    """With ``far``: poses more than ``far`` above the skin get an upper bound below ``-far``
    (as the exact value is), the others and the contact point stay exact, and exact_max gives
    the exact maximum over any set of poses (the report's indentation and early-touch values)."""
    from deepmp_edge.safety.contact_rules import exact_max

    q = np.array([contact_pose(p, dx) for p in (-0.12, -0.08, -0.05, -0.035, -0.02, -0.004, 0.003)
                  for dx in (-0.02, 0.0, 0.02)])
    pts = _finger_points(q)
    brute = scene.normal_depth(pts.reshape(-1, 3)).reshape(pts.shape[:2])
    far = 0.03
    deepest, contact, exact = tactile_depths(scene, pts, far=far)
    truth = brute.max(axis=1)
    np.testing.assert_array_equal(contact, brute[:, -1])
    np.testing.assert_array_equal(deepest[exact], truth[exact])
    assert np.all(deepest[~exact] < -far) and np.all(truth[~exact] <= deepest[~exact])
    assert (~exact).sum() >= 6 and exact.sum() >= 6  # both kinds occur
    rng = np.random.default_rng(2)
    for mask in [np.ones(len(q), bool), ~exact, exact] + [rng.random(len(q)) < 0.3 for _ in range(5)]:
        d, e = deepest.copy(), exact.copy()
        want = truth[mask].max() if mask.any() else -np.inf
        assert exact_max(scene, pts, d, e, mask) == want
