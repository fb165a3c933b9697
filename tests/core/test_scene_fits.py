"""The scene's plane fits and hole filling after the issue-12 speed-ups compute what the slower
forms they replace computed: the 3 x 3 scatter matrix's eigenvector is the centred points' last
singular vector, the RANSAC's blockwise inlier counts are the whole sample's, levelling reads the
table as the (P, 3) point-list form did, the hole filling equals OpenCV's whole-frame erosion, and
the depth's dtype does not change a point."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics, depth_to_points, transform_points
from deepmp_edge.core.raster import fill_holes, fill_holes_dense
from deepmp_edge.safety import scene as S


def _plane_points(rng: np.random.Generator, n: int, normal: np.ndarray, noise: float) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-0.3, 0.3, size=(n, 2))
    return (np.array([0.5, 0.0, 0.02]) + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, noise, (n, 1)) * normal)


@pytest.mark.parametrize("seed", range(6))
def test_plane_fit_is_the_svd_normal(seed):
    rng = np.random.default_rng(seed)
    normal = np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), 1.0])
    p = _plane_points(rng, int(rng.integers(200, 20000)), normal, 10 ** rng.uniform(-5, -2.5))
    n, c = S._plane_fit(*p.T)
    centre = p.mean(axis=0)
    vt = np.linalg.svd(p - centre, full_matrices=False)[2][2]
    vt = vt if vt[2] > 0 else -vt
    assert n[2] > 0 and abs(np.linalg.norm(n) - 1) < 1e-14
    assert np.max(np.abs(n - vt)) < 1e-12
    assert np.max(np.abs(c - centre)) < 1e-15
    # and the normal is the table's: within the noise of the true one
    assert np.degrees(np.arccos(min(1.0, n @ normal / np.linalg.norm(normal)))) < 0.5


def test_ransac_counts_blockwise_as_on_the_whole_sample():
    rng = np.random.default_rng(4)
    table = _plane_points(rng, 6000, np.array([0.02, -0.01, 1.0]), 0.001)
    dome = rng.uniform([0.4, -0.1, 0.0], [0.6, 0.1, 0.08], size=(2500, 3))
    p = np.concatenate([table, dome])
    nb, off, inl = S._ransac_plane(p, np.random.default_rng(0))
    # the same draws, counted on the whole (2000 x 200) matrix at once
    r = np.random.default_rng(0)
    idx = r.integers(0, len(p), size=(200, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    n = n[nn > 1e-9] / nn[nn > 1e-9, None]
    n *= np.sign(n[:, 2:3] + 1e-12)
    d = np.einsum("ij,ij->i", n, a[nn > 1e-9])
    sub = p[r.integers(0, len(p), size=2000)]
    best = int(np.argmax((np.abs(sub @ n.T - d) < 0.004).sum(axis=0)))
    assert np.array_equal(inl, np.abs(p @ n[best] - d[best]) < 0.004)
    assert inl.sum() >= 0.95 * len(table) and inl[len(table):].mean() < 0.3
    assert np.degrees(np.arccos(nb[2])) < 2.0 and abs(off - nb @ table.mean(axis=0)) < 1e-3


def _level_reference(depth, intr, extrinsics, table_height=0.0, band=0.02, tol=0.003, iters=4, stride=4):
    """level_camera's plane as it was computed before (point list, SVD per iteration)."""
    cam, _ = depth_to_points(np.asarray(depth, dtype=np.float64), intr, stride=stride)
    p = transform_points(extrinsics, cam)
    sel = np.abs(p[:, 2] - table_height) < band
    for _ in range(iters):
        q = p[sel]
        c = q.mean(axis=0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][2]
        n = n if n[2] > 0 else -n
        sel = np.abs((p - c) @ n) < tol
    return n, c, int(sel.sum())


def test_level_camera_reads_the_table_as_the_point_list_form_did():
    from deepmp_edge.sim.domain import perturb_extrinsics
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    for k, (rot, z) in enumerate([([0.4, -0.3, 0.0], 0.002), ([0.0, 0.0, 0.0], 0.0), ([-0.2, 0.5, 0.3], -0.003)]):
        true = perturb_extrinsics(camera_extrinsics(), np.radians(rot), np.array([0.0, 0.0, z]))
        _, depth = render_scene(Phantom(0.44 + 0.02 * k, -0.05, 0.4 * k), np.random.default_rng(k), extrinsics=true)
        cam = S.level_camera(depth, D435I, camera_extrinsics())
        n, c, inliers = _level_reference(depth, D435I, camera_extrinsics())
        assert cam.inliers == inliers
        assert abs(cam.tilt - float(np.arccos(np.clip(n[2], -1, 1)))) < 1e-10
        again = S.level_camera(depth.astype(np.float64), D435I, camera_extrinsics())  # float64 depth: the same pose
        assert np.max(np.abs(again.extrinsics - cam.extrinsics)) < 1e-15


def test_fill_holes_equals_the_whole_frame_erosion():
    rng = np.random.default_rng(8)
    for k in range(16):
        d = rng.uniform(0.4, 0.6, size=(40, 50)).astype(np.float32)
        d[rng.random(d.shape) < 0.15 * (k % 5)] = 0.0
        if k % 3 == 0:
            d[rng.integers(0, 40):, : rng.integers(0, 50)] = 0.0  # a wide hole at the border
        if k == 7:
            d[:] = 0.0
        r = 2 + 2 * (k % 12)
        want = fill_holes_dense(d.copy(), r)
        assert np.array_equal(fill_holes(d, r), want), k
        assert np.array_equal(fill_holes(d.astype(np.float64), r), want), k
    empty = np.zeros((30, 40), np.float32)
    assert np.array_equal(fill_holes(empty), empty)  # nothing to fill from


def test_depth_to_points_is_the_same_for_float32_and_float64_depth():
    rng = np.random.default_rng(2)
    d = rng.uniform(0.3, 0.7, size=(D435I.height, D435I.width)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0.0
    for stride in (1, 4, 6):
        p32, uv32 = depth_to_points(d, D435I, stride)
        p64, uv64 = depth_to_points(d.astype(np.float64), D435I, stride)
        assert p32.dtype == np.float64 and np.array_equal(p32, p64) and np.array_equal(uv32, uv64)
    with pytest.raises(ValueError):
        depth_to_points(np.where(d > 0.6, np.nan, d).astype(np.float32), D435I, 4)
