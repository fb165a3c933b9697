"""Issue 12's faster safety-stage parts give exactly what they replace: the scene's height
lookup and phantom box, stage 6's ray-cast face index, batched placements and vectorised
broadphase, the ProMP basis of the orders asked for."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, inverse_kinematics, load_panda
from deepmp_edge.safety import SafetyConfig, Scene
from deepmp_edge.safety import coal_model as cm
from deepmp_edge.safety import ray_depth as rd
from deepmp_edge.safety import verify as vf
from deepmp_edge.safety.scene import RASTER_RES
from deepmp_edge.sim.dome import DOME_CENTRE, contact_pose, dome_mesh

SAFETY = SafetyConfig.load()


@pytest.fixture(scope="module")
def scene():
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def _configurations(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = [contact_pose(0.002, dx) for dx in (-0.02, 0.0, 0.04)]
    base.append(inverse_kinematics(np.array([0.35, 0.25, 0.01]), axis=np.array([0.0, 0.0, -1.0]), q0=HOME))
    lim = load_panda().limits
    q = np.array(base)[rng.integers(0, len(base), n)] + rng.normal(0, 0.1, (n, 7))
    return np.clip(q, lim.lower, lim.upper)


def _bilinear_reference(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """The height lookup as it was: boolean-mask gathers of the four corners."""
    origin, heights = scene._raster
    g = (xy - origin) / RASTER_RES
    i0 = np.floor(g).astype(np.int64)
    fr = g - i0
    nx, ny = heights.shape
    out = np.full(len(xy), scene.table_height)
    ok = (i0[:, 0] >= 0) & (i0[:, 1] >= 0) & (i0[:, 0] < nx - 1) & (i0[:, 1] < ny - 1)
    i, j, fx, fy = i0[ok, 0], i0[ok, 1], fr[ok, 0], fr[ok, 1]
    out[ok] = (heights[i, j] * (1 - fx) * (1 - fy) + heights[i + 1, j] * fx * (1 - fy)
               + heights[i, j + 1] * (1 - fx) * fy + heights[i + 1, j + 1] * fx * fy)
    return out


def test_surface_height_is_bit_identical_to_the_masked_lookup(scene):
    lo, hi = scene.phantom_bounds
    rng = np.random.default_rng(3)
    xy = rng.uniform(lo[:2] - 0.03, hi[:2] + 0.03, (20000, 2))  # on, at the border of and off the raster
    xy[:50] = scene._raster[0] + RASTER_RES * rng.integers(-2, 5, (50, 2))  # exactly on raster nodes
    got = scene.surface_height(xy)
    np.testing.assert_array_equal(got, _bilinear_reference(scene, xy))
    assert (got > scene.table_height).mean() > 0.3  # the phantom is hit, not only the table


def test_phantom_bounds_are_the_vertex_box_and_read_only(scene):
    lo, hi = scene.phantom_bounds
    np.testing.assert_array_equal(lo, scene.phantom_vertices.min(axis=0))
    np.testing.assert_array_equal(hi, scene.phantom_vertices.max(axis=0))
    assert scene.phantom_bounds[0] is lo  # computed once
    with pytest.raises(ValueError):
        lo[0] = 0.0
    empty = Scene(0.1, np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    elo, ehi = empty.phantom_bounds
    assert np.all(elo == np.inf) and np.all(ehi == -np.inf)


def _candidates_reference(p, vertices, faces):
    tri = vertices[faces]
    lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
    inside = np.all((p[:, None, :2] >= lo[None] - 1e-12) & (p[:, None, :2] <= hi[None] + 1e-12), axis=2)
    return np.nonzero(inside)


def test_face_cells_keep_every_face_whose_box_holds_a_point(scene):
    """The binned candidates, filtered by the box test, are exactly the brute-force (point, face)
    pairs in the same order; points on vertices and edges, off the mesh, NaN-free."""
    v, f = scene.phantom_vertices, scene.phantom_faces
    rng = np.random.default_rng(4)
    lo, hi = scene.phantom_bounds
    p = rng.uniform(lo - 0.02, hi + 0.02, (4000, 3))
    p[:400, :2] = v[rng.integers(0, len(v), 400), :2]  # exactly on vertices (box borders)
    a = v[f[:200, 0], :2]
    b = v[f[:200, 1], :2]
    p[400:600, :2] = a + 0.5 * (b - a)  # on edges
    tri, flo, fhi, cells = rd._face_index(v, f)
    pi, fi = cells.candidates(p[:, :2])
    keep = np.all((p[pi, :2] >= flo[fi] - 1e-12) & (p[pi, :2] <= fhi[fi] + 1e-12), axis=1)
    ref = _candidates_reference(p, v, f)
    np.testing.assert_array_equal(pi[keep], ref[0])
    np.testing.assert_array_equal(fi[keep], ref[1])
    assert len(pi) < 0.05 * len(p) * len(f)  # and it is a real filter


def test_face_index_is_kept_per_scene_and_not_for_writable_arrays(scene):
    """Two scenes get their own index (keyed by the arrays themselves); writable arrays (which
    could change under a cached index) are never kept."""
    v, f = dome_mesh()
    other = Scene(0.0, v + np.array([0.05, 0.0, 0.01]), f)
    p = np.array(DOME_CENTRE[:2].tolist() + [0.0]) + np.array([[0.0, 0.0, 0.02], [0.02, 0.01, 0.03], [-0.03, 0.0, 0.0]])
    for s in (scene, other, scene):
        got = rd.normal_depth(p, s.phantom_vertices, s.phantom_faces, s.table_height)
        fresh = rd.normal_depth(p, s.phantom_vertices.copy(), s.phantom_faces.copy(), s.table_height)
        np.testing.assert_array_equal(got, fresh)
    assert rd._face_index(scene.phantom_vertices, scene.phantom_faces) is rd._face_index(scene.phantom_vertices,
                                                                                          scene.phantom_faces)
    w = v.copy()
    before = rd.normal_depth(p, w, f, 0.0)
    w[:, 2] += 0.01  # the same array object, changed: the result follows
    after = rd.normal_depth(p, w, f, 0.0)
    assert np.all(after > before)  # every point is over the dome, which rose
    np.testing.assert_array_equal(after, rd.normal_depth(p, w.copy(), f, 0.0))


def test_stage6_placements_equal_pinocchio_and_a_mismatch_is_a_bug():
    import pinocchio as pin

    panda = load_panda()
    data = panda.model.createData()
    q = _configurations(40, seed=6)
    oMi, approach = vf._placements(q)
    for n in range(len(q)):
        pin.forwardKinematics(panda.model, data, q[n])
        ref = np.array([data.oMi[j].homogeneous for j in range(8)])
        assert np.abs(ref - oMi[n]).max() <= 1e-12
        axis = pin.updateFramePlacement(panda.model, data, panda.contact_frame).rotation[:, 2]
        assert np.abs(axis - approach[n]).max() <= 1e-12
    vf._same_placement(oMi[0, 7], oMi[0, 7] + 0.5 * vf.FK_TOLERANCE)
    with pytest.raises(RuntimeError, match="disagree"):
        vf._same_placement(oMi[0, 7], oMi[0, 7] + np.where(np.eye(4) > 0, 0.0, 1e-6))
    with pytest.raises(RuntimeError, match="disagree"):
        vf._same_placement(oMi[0, 7], np.full((4, 4), np.nan))


def _broadphase_reference(gm, scene, oMi, lift, lifted, margins):
    """Stage 6's broadphase as it was: one pair at a time."""
    centres, radii, joints, kind = cm._balls(gm)
    bc, brot, bh = cm._boxes(gm)
    m = oMi[:, joints]
    c = np.einsum("sgab,gb->sga", m[:, :, :3, :3], centres) + m[:, :, :3, 3]
    rot = np.einsum("sgab,gbc->sgac", m[:, :, :3, :3], brot)
    oc = np.einsum("sgab,gb->sga", m[:, :, :3, :3], bc) + m[:, :, :3, 3]
    extent = np.einsum("sgab,gb->sga", np.abs(rot), bh)
    if lifted:
        c[:, lifted] += lift[:, None]
        oc[:, lifted] += lift[:, None]
    lb = np.empty((len(oMi), len(gm.collisionPairs)))
    for p, cp in enumerate(gm.collisionPairs):
        a, b = cp.first, cp.second
        ka, kb = kind[a], kind[b]
        if ka and kb:
            lb[:, p] = -np.inf
            continue
        if ka:
            a, b, ka, kb = b, a, kb, ka
        if kb == 0:
            lb[:, p] = np.linalg.norm(c[:, a] - c[:, b], axis=1) - radii[a] - radii[b]
            s = np.flatnonzero(lb[:, p] <= margins[p] + 1e-3)
            if len(s):
                ra_, rb_ = rot[s, a], rot[s, b]
                axes = np.concatenate([ra_, rb_], axis=2)
                d = np.abs(np.einsum("sc,sck->sk", oc[s, a] - oc[s, b], axes))
                pa = np.abs(np.einsum("sck,scl->skl", axes, ra_)) @ bh[a]
                pb = np.abs(np.einsum("sck,scl->skl", axes, rb_)) @ bh[b]
                lb[s, p] = np.maximum(lb[s, p], (d - pa - pb).max(axis=1))
        elif kb == 1:
            lb[:, p] = np.maximum(c[:, a, 2] - radii[a], oc[:, a, 2] - extent[:, a, 2]) - scene.table_height
        else:
            lo, hi = scene.phantom_bounds
            ball = np.linalg.norm(np.maximum(np.maximum(lo - c[:, a], c[:, a] - hi), 0.0), axis=1) - radii[a]
            gap = np.maximum(np.maximum(lo - (oc[:, a] + extent[:, a]), (oc[:, a] - extent[:, a]) - hi), 0.0)
            lb[:, p] = np.maximum(ball, np.linalg.norm(gap, axis=1))
    return lb, margins


def test_vectorised_broadphase_keeps_the_pairs_the_per_pair_loop_keeps(scene):
    """Same kept pairs wherever the per-pair bound is not within 1e-12 of its threshold."""
    import pinocchio as pin

    gm, pairs, n_main, n_tact, lifted, _ = cm._geometry(scene, SAFETY)
    gd = pin.GeometryData(gm)
    for i, (_, _, margin, _) in enumerate(pairs):
        gd.collisionRequests[i].security_margin = margin
    margins = np.array([gd.collisionRequests[i].security_margin for i in range(len(gm.collisionPairs))])
    oMi, approach = vf._placements(_configurations(80, seed=7))
    lift = -SAFETY.indentation_limit * approach
    got = cm._broadphase(gm, scene, oMi, lift, list(lifted), margins)
    lb, _ = _broadphase_reference(gm, scene, oMi, lift, list(lifted), margins)
    ref = lb <= margins[None] + 1e-3
    edge = np.abs(lb - (margins[None] + 1e-3)) < 1e-12
    assert np.array_equal(got[~edge], ref[~edge])
    assert 0.02 < ref.mean() < 0.6  # exercised: pairs kept and pairs dropped


@pytest.mark.parametrize("max_order", [0, 1, 2, 3])
def test_basis_of_the_orders_asked_for_equals_the_full_pass(max_order):
    cfg = promp.ProMPConfig.for_task("wpp")
    z = np.random.default_rng(8).uniform(-0.05, 1.05, 500)
    full = promp.basis_derivatives(z, cfg, 3)
    got = promp.basis_derivatives(z, cfg, max_order)
    assert len(got) == max_order + 1
    for a, b in zip(got, full):
        np.testing.assert_array_equal(a, b)
