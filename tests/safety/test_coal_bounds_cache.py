"""Stage 6's broadphase reads each robot object's local box once per process
(safety/coal_model._object_bounds), not once per scene: every scene's balls and boxes are the
ones read from that scene's own model, to the bit."""

from __future__ import annotations

import coal
import numpy as np

from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety import coal_model as cm
from deepmp_edge.sim.dome import dome_mesh

SAFETY = SafetyConfig.load()


def _read(gm) -> tuple:
    """Balls and boxes read from the model's objects themselves (the code before the cache)."""
    n = len(gm.geometryObjects)
    centres, radii = np.zeros((n, 3)), np.zeros(n)
    bc, rots, halves = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    for g, o in enumerate(gm.geometryObjects):
        if o.name in ("table", "phantom"):
            continue
        geom = o.geometry
        if isinstance(geom, coal.Box):
            corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * np.asarray(geom.halfSide)
            lo, hi = -np.asarray(geom.halfSide), np.asarray(geom.halfSide)
        else:
            geom.computeLocalAABB()
            lo, hi = np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        m = np.asarray(o.placement.homogeneous)
        pts = corners @ m[:3, :3].T + m[:3, 3]
        centres[g] = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        radii[g] = np.linalg.norm(pts - centres[g], axis=1).max() * (1 + 1e-9) + 1e-9
        bc[g] = m[:3, :3] @ (0.5 * (lo + hi)) + m[:3, 3]
        rots[g] = m[:3, :3]
        halves[g] = 0.5 * (hi - lo) * (1 + 1e-9) + 1e-9
    return centres, radii, bc, rots, halves


def test_every_scene_gets_the_bounds_of_its_own_model():
    v, f = dome_mesh()
    scenes = [Scene(0.0, v, f), Scene(0.012, v + np.array([0.03, -0.02, 0.012]), f), Scene(-0.004, v[:0], f[:0])]
    seen = 0
    for scene in scenes:
        gm = cm._geometry(scene, SAFETY)[0]
        centres, radii, joints, kind = cm._balls(gm)
        bc, rots, halves = cm._boxes(gm)
        want = _read(gm)
        for got, exp in zip((centres, radii, bc, rots, halves), want):
            assert got.shape == exp.shape and np.array_equal(got, exp)
        assert list(kind) == [1 if o.name == "table" else 2 if o.name == "phantom" else 0 for o in gm.geometryObjects]
        seen += sum(o.name.endswith("_lifted") for o in gm.geometryObjects)
    assert seen > 0  # the lifted tactile copies (clones made per scene) are covered
    assert all(not a.flags.writeable for b in cm._OBJECT_BOUNDS.values() for a in b if isinstance(a, np.ndarray))
