"""Issue 12: the faster perception steps give the previous numbers bit for bit (the camera's
levelling stopping once its refits repeat, the nipple's points on its masked pixels only, the
consistency check's colour statistics from channel planes, its texture share by a count); each
is checked against the code it replaced, kept here as the reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics, pixel_rays
from deepmp_edge.core.geometry import rotation_between
from deepmp_edge.planning import consistency as cons
from deepmp_edge.planning import perception as perc
from deepmp_edge.planning.config import ConsistencyConfig
from deepmp_edge.safety import scene as sc


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))


def _level_reference(depth, intr, extrinsics, table_height=0.0, band=0.02, tol=0.003, iters=4, stride=4):
    """safety/scene.level_camera as it was (every refit run)."""
    d = np.asarray(depth, dtype=np.float64)
    t = np.asarray(extrinsics, dtype=float)
    z = d[::stride, ::stride]
    ok = z > 0
    rx, ry = pixel_rays(np.arange(0, intr.width, stride), np.arange(0, intr.height, stride), intr)
    px, py, pz = ((((r[0] * rx[None, :] + r[1] * ry[:, None] + r[2]) * z) + r[3])[ok] for r in t[:3])
    sel = np.abs(pz - table_height) < band
    n, c = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, table_height])
    for _ in range(iters):
        if sel.sum() < 500:
            raise sc.SceneError("no table")
        n, c = sc._plane_fit(px[sel], py[sel], pz[sel])
        sel = np.abs((px - c[0]) * n[0] + (py - c[1]) * n[1] + (pz - c[2]) * n[2]) < tol
    rot = rotation_between(n, np.array([0.0, 0.0, 1.0]))
    o = t[:3, 3]
    table_after = float(n @ (c - o) + o[2])
    out = np.eye(4)
    out[:3, :3] = rot @ t[:3, :3]
    out[:3, 3] = o - np.array([0.0, 0.0, table_after - table_height])
    return out, float(np.arccos(np.clip(n[2], -1.0, 1.0))), table_height - table_after, int(sel.sum())


def _detect_reference(depth, intr, extrinsics, heights, band=0.001, radius=0.002):
    """The tail of planning/perception.detect_nipple as it was (every box pixel's point)."""
    h, h32, (obj, box) = heights.heights, heights.filled, heights.dome
    y0, y1, x0, x1 = box
    from deepmp_edge.core.raster import median_window

    h_filled = median_window(h32, 5, box)
    top = float(np.max(h_filled[obj]))
    hb = h[y0:y1, x0:x1]
    near = obj & np.isfinite(hb) & (hb >= top - band) & (hb <= top + band)
    if not np.any(near):
        near = obj & (h_filled >= top - band)
    grid = perc._box_points(depth, intr, extrinsics, box)
    xy = np.median(grid[near][:, :2], axis=0)
    pts = grid[obj & np.isfinite(hb)]
    close = np.linalg.norm(pts[:, :2] - xy, axis=1) <= radius
    return np.array([xy[0], xy[1], float(np.median(pts[close, 2]))])


def _body_reference(rgb, outside, inside):
    inner = inside > 6
    ring = (outside > 5) & (outside <= 20)
    if inner.sum() < 20 or ring.sum() < 20:
        return 0.0
    lab = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2LAB).astype(np.float32)
    a, b = lab[inner], lab[ring]
    pooled = np.sqrt((a.var(axis=0) + b.var(axis=0)) / 2) + 1.0
    return float(np.linalg.norm((a.mean(axis=0) - b.mean(axis=0)) / pooled))


@pytest.fixture(scope="module")
def frames():
    """Rendered frames: three phantoms, one with its camera tilted (levelling refits), one with holes."""
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rng = np.random.default_rng(21)
    out = []
    for k in range(3):
        rgb, depth = render_scene(Phantom(0.40 + 0.04 * k, -0.05 + 0.03 * k, 0.7 * k), rng)
        out.append((rgb, depth.astype(np.float32), camera_extrinsics()))
    rgb, depth, _ = out[0]
    tilted = camera_extrinsics().copy()
    tilted[:3, :3] = tilted[:3, :3] @ cv2.Rodrigues(np.array([0.01, -0.008, 0.0]))[0]
    holes = depth.copy()
    holes[rng.random(depth.shape) < 0.05] = 0.0
    out += [(rgb, depth, tilted), (rgb, holes, camera_extrinsics())]
    return out


def test_level_camera_is_the_previous_levelling(frames):
    for _, depth, ext in frames:
        for iters in (1, 4, 8):
            cam = sc.level_camera(depth, D435I, ext, iters=iters)
            ref = _level_reference(depth, D435I, ext, iters=iters)
            assert _same(cam.extrinsics, ref[0]) and (cam.tilt, cam.offset, cam.inliers) == ref[1:]


def test_mask_points_are_the_box_points():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.4, 0.6, (D435I.height, D435I.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    ext = camera_extrinsics()
    for _ in range(10):
        y0, x0 = int(rng.integers(0, 400)), int(rng.integers(0, 560))
        box = (y0, y0 + int(rng.integers(1, 80)), x0, x0 + int(rng.integers(1, 80)))
        mask = rng.random((box[1] - box[0], box[3] - box[2])) < rng.uniform(0, 1)
        grid = perc._box_points(depth, D435I, ext, box)[mask]
        got = perc._mask_points(depth, D435I, ext, box, mask, 3)
        assert all(_same(got[k], grid[:, k]) for k in range(3))
        assert len(perc._mask_points(depth, D435I, ext, box, mask, 2)) == 2


def test_detect_nipple_and_consistency_parts_are_the_previous_ones(frames):
    cfg = ConsistencyConfig()
    for rgb, depth, ext in frames:
        ext = sc.level_camera(depth, D435I, ext).extrinsics
        heights = perc.depth_heights(depth, D435I, ext)
        nip = perc.detect_nipple(rgb, depth, D435I, ext, heights=heights)
        assert _same(nip.position, _detect_reference(depth, D435I, ext, heights))
        g = cons._grey(rgb)
        lap = np.abs(cv2.Laplacian(g, cv2.CV_32F))
        tex = cons.texture_stats(rgb, cfg, g)
        assert tex.texture_fraction == float(np.mean(lap > cfg.laplacian_level)) and tex.grey_std == float(g.std())
        mask = heights.dome[0]
        y0, y1, x0, x1 = heights.dome[1]
        crop = np.asarray(rgb)[y0:y1, x0:x1]
        outside, inside = cons._outline_distances(mask)
        assert cons._body_contrast(crop, outside, inside) == _body_reference(crop, outside, inside)
    # an image whose dome and ring are too small for the body test: the same 0.0
    tiny = np.zeros((30, 30), bool)
    tiny[14:16, 14:16] = True
    o, i = cons._outline_distances(tiny)
    assert cons._body_contrast(np.zeros((30, 30, 3), np.uint8), o, i) == 0.0 == _body_reference(np.zeros((30, 30, 3), np.uint8), o, i)


def test_consistency_refuses_in_the_previous_order(frames):
    """The dome and its wide blur are begun before the texture statistics: a texture-free image is
    still refused first (even when the heights would not fit), then the heights' own error, and a
    good frame measures as consistency() itself does."""
    rgb, depth, ext = frames[0]
    ext = sc.level_camera(depth, D435I, ext).extrinsics
    heights = perc.depth_heights(depth, D435I, ext)
    flat = np.full_like(rgb, 128)
    with pytest.raises(cons.InconsistentFrame, match="texture-free"):
        cons.check_frame_consistency(flat, depth, D435I, ext, table_height=0.01, heights=heights)
    with pytest.raises(ValueError, match="heights: computed for"):
        cons.check_frame_consistency(rgb, depth, D435I, ext, table_height=0.01, heights=heights)
    got = cons.check_frame_consistency(rgb, depth, D435I, ext, heights=heights)
    want = cons.consistency(rgb, depth, D435I, ext, heights=heights)
    assert got.__dict__.keys() == want.__dict__.keys()
    assert all(_same(v, want.__dict__[k]) if v is not None else want.__dict__[k] is None for k, v in got.__dict__.items())
