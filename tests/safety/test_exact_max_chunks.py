"""exact_max's first chunk only decides how many tactile_depths calls it takes: the maximum is the
brute-force exact one for any chunk size, over poses mostly far above the skin (an RTP reach's
early window: every bound loose), and the poses it made exact hold their exact depths."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.safety import Scene
from deepmp_edge.safety import contact_rules as cr
from deepmp_edge.safety.mesh_tier import _transform
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.sim.dome import contact_pose, dome_mesh

GEO = robot_geometry()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


@pytest.mark.parametrize("chunk", [1, 8, 32, 1000])
def test_the_maximum_is_exact_for_any_first_chunk(scene, chunk, monkeypatch):
    rng = np.random.default_rng(chunk)
    q = np.array([contact_pose(p, dx) for p in (-0.12, -0.08, -0.06, -0.05, -0.04, -0.033) for dx in (-0.02, 0.0, 0.02)])
    q = np.concatenate([q, q[rng.integers(0, len(q), 40)] + rng.normal(0, 0.02, (40, 7))])
    tg = np.flatnonzero(np.array(GEO.groups) == "tactile")
    local = np.concatenate([GEO.vertices[g] for g in tg] + [GEO.contact_point[None]])
    pts = _transform(joint_poses(q)[:, 7], local)
    truth = scene.normal_depth(pts.reshape(-1, 3)).reshape(pts.shape[:2]).max(axis=1)
    deepest, _, exact = cr.tactile_depths(scene, pts, far=0.03)
    assert (~exact).sum() > 20  # mostly bounds: the maximum needs refining
    monkeypatch.setattr(cr, "EXACT_CHUNK", chunk)
    for mask in (np.ones(len(q), bool), ~exact, rng.random(len(q)) < 0.5):
        d, e = deepest.copy(), exact.copy()
        assert cr.exact_max(scene, pts, d, e, mask) == truth[mask].max()
        np.testing.assert_array_equal(d[e], truth[e])  # what it made exact is exact
        assert np.all(d[~e] >= truth[~e])  # the rest still bounds
