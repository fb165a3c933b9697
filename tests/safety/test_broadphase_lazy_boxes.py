"""Stage 6's broadphase poses the oriented boxes only where the balls do not drop a pair: it keeps
exactly the pairs that posing every box at every sample keeps (not only off the threshold)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.robot import HOME, inverse_kinematics, load_panda
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety import coal_model as cm
from deepmp_edge.safety import verify as vf
from deepmp_edge.safety.robot_geometry import norm3
from deepmp_edge.sim.dome import contact_pose, dome_mesh

SAFETY = SafetyConfig.load()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _every_box(gm, scene, oMi, lift, lifted, margins, boxes=True):
    """The broadphase as it was (every box posed at every sample), the same arithmetic;
    ``boxes=False``: the balls' bounds alone."""
    centres, radii, joints, kind = cm._balls(gm)
    bc, brot, bh = cm._boxes(gm)
    m = oMi[:, joints]
    r, t = m[:, :, :3, :3], m[:, :, :3, 3]
    c = cm._times(r, centres) + t
    oc = cm._times(r, bc) + t
    rot = np.stack([cm._times(r, brot[:, :, k]) for k in range(3)], axis=3)
    extent = cm._times(np.abs(rot), bh)
    if lifted:
        c[:, lifted] += lift[:, None]
        oc[:, lifted] += lift[:, None]
    rr, table, ph, none = cm._pair_kinds(gm)
    lb = np.empty((len(oMi), len(gm.collisionPairs)))
    lb[:, none] = -np.inf
    a, b, p = rr[:, 0], rr[:, 1], rr[:, 2]
    lb[:, p] = norm3(c[:, a] - c[:, b]) - radii[a] - radii[b]
    s, i = np.nonzero(lb[:, p] <= margins[p] + 1e-3)
    a, b = a[i], b[i]
    axes = np.concatenate([rot[s, a], rot[s, b]], axis=2)
    d = np.abs(np.einsum("sc,sck->sk", oc[s, a] - oc[s, b], axes))
    pa = np.einsum("skl,sl->sk", np.abs(np.einsum("sck,scl->skl", axes, rot[s, a])), bh[a])
    pb = np.einsum("skl,sl->sk", np.abs(np.einsum("sck,scl->skl", axes, rot[s, b])), bh[b])
    if boxes:
        lb[s, p[i]] = np.maximum(lb[s, p[i]], (d - pa - pb).max(axis=1))
    a, p = table[:, 0], table[:, 1]
    box = oc[:, a, 2] - extent[:, a, 2] if boxes else -np.inf
    lb[:, p] = np.maximum(c[:, a, 2] - radii[a], box) - scene.table_height
    a, p = ph[:, 0], ph[:, 1]
    lo, hi = scene.phantom_bounds
    ball = norm3(np.maximum(np.maximum(lo - c[:, a], c[:, a] - hi), 0.0)) - radii[a]
    gap = np.maximum(np.maximum(lo - (oc[:, a] + extent[:, a]), (oc[:, a] - extent[:, a]) - hi), 0.0)
    lb[:, p] = np.maximum(ball, norm3(gap)) if boxes else ball
    return lb <= margins[None] + 1e-3


def _near_table_and_dome(n: int, seed: int) -> np.ndarray:
    """Configurations around contact on the dome and the hand low over the table, and a third
    anywhere within the joint limits (the arm folded onto itself: self pairs near)."""
    rng = np.random.default_rng(seed)
    base = [contact_pose(0.002, dx) for dx in (-0.02, 0.0, 0.04)]
    base.append(inverse_kinematics(np.array([0.35, 0.25, 0.01]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME))
    lim = load_panda().limits
    q = np.array(base)[rng.integers(0, len(base), n)] + rng.normal(0, 0.15, (n, 7))
    q[::3] = rng.uniform(lim.lower, lim.upper, (len(q[::3]), 7))
    return np.clip(q, lim.lower, lim.upper)


@pytest.mark.parametrize("seed", [11, 12])
def test_lazy_boxes_keep_exactly_the_pairs_every_box_keeps(scene, seed):
    gm, pairs, *_ = cm._geometry(scene, SAFETY)
    lifted = cm._geometry(scene, SAFETY)[4]
    margins = vf._verify_model(scene, SAFETY)[7]
    oMi, approach = vf._placements(_near_table_and_dome(300, seed))
    lift = -SAFETY.indentation_limit * approach
    got = cm._broadphase(gm, scene, oMi, lift, list(lifted), margins)
    ref = _every_box(gm, scene, oMi, lift, list(lifted), margins)
    np.testing.assert_array_equal(got, ref)
    kinds = {k: [i for i, pr in enumerate(pairs) if pr[3] == k] for k in ("table", "phantom", "self")}
    balls = _every_box(gm, scene, oMi, lift, list(lifted), margins, boxes=False)
    assert not (ref & ~balls).any()  # the boxes only ever drop more
    for k, cols in kinds.items():  # every kind of pair is kept somewhere, and dropped by the boxes somewhere
        assert ref[:, cols].any(), k
        assert (balls[:, cols] & ~ref[:, cols]).any(), k
