"""Issue 12: the frame OOD gate's faster features are the previous ones bit for bit.

The gate's threshold is one validation frame's conformal score, so its features are kept to the
last bit: each faster piece (the table fit stopping once its kept pixels repeat, the partition
median, the descriptor's colour statistics from channel planes) is
checked here against the code it replaced, kept below as the reference."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from deepmp_edge.core import frame_descriptor as fd
from deepmp_edge.core import frame_ood as fo
from deepmp_edge.core import raster


def _table_heights_reference(depth, stride=4, iterations=5):
    """core/frame_descriptor.table_heights as it was (np.median, every iteration run)."""
    d = np.asarray(depth, dtype=float)
    h, w = d.shape
    ok = np.isfinite(d) & (d > 0)
    out = np.full(d.shape, np.nan)
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    sub = ok[::stride, ::stride]
    if sub.sum() < 100:
        return out
    u, v, z = us[sub].astype(float) / w, vs[sub].astype(float) / h, d[::stride, ::stride][sub]
    a = np.stack([u, v, np.ones_like(u)], axis=1)
    inv = 1.0 / z
    keep = np.ones(len(z), bool)
    coef = np.zeros(3)
    for _ in range(iterations):
        if keep.sum() < 50:
            break
        coef, *_ = np.linalg.lstsq(a[keep], inv[keep], rcond=None)
        zp = 1.0 / np.maximum(a @ coef, 1e-6)
        r = zp - z
        rk = r[keep]
        mad = float(np.median(np.abs(rk - np.median(rk))))
        keep = np.abs(r) < max(0.004, 2.5 * 1.4826 * mad)
    uu, vv = np.arange(w)[None, :], np.arange(h)[:, None]
    plane = 1.0 / np.maximum(coef[0] * uu / w + coef[1] * vv / h + coef[2], 1e-6)
    plane -= d
    return np.where(ok, plane, out)


def _descriptor_reference(col, ht):
    """core/frame_descriptor._descriptor as it was (the colour statistics of col[mask] rows)."""
    ok = np.isfinite(ht)
    n_ok = max(int(ok.sum()), 1)
    hv = np.where(ok, ht, -1.0)
    big = fd.largest_object(ht)
    hb = hv[big]
    profile = [np.log10(max(np.sum(hb > t) / n_ok, fd.AREA_FLOOR)) for t in fd.HEIGHT_LEVELS]
    lum = col @ np.array([0.299, 0.587, 0.114])
    obj = big & (hv >= fd.OBJECT_HEIGHT)
    if obj.sum() >= 20:
        oc, ol = col[obj], lum[obj]
        colour = [*oc.mean(axis=0), *oc.std(axis=0), float(np.quantile(ol, 0.05)), float(np.quantile(ol, 0.5))]
    else:
        colour = [0.0] * 8
    tab = ok & (np.abs(hv) < 0.003)
    table = list(col[tab].mean(axis=0)) if tab.sum() >= 20 else [0.0, 0.0, 0.0]
    top = float(np.quantile(ht[big], 0.99)) if big.sum() >= 20 else 0.0
    extra = [1.0 - ok.mean(), float(np.mean(lum < 0.12)), top]
    return np.array([*profile, *colour, *table, *extra], dtype=float)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))


def _synthetic_depth(rng, shape=(120, 160)):
    """A tilted table seen from ~0.55 m with a dome, a box, holes and flying pixels."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    z = 0.55 + rng.uniform(-0.03, 0.03) * (u / w - 0.5) + rng.uniform(-0.03, 0.03) * (v / h - 0.5)
    cy, cx, r = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w, rng.uniform(0.1, 0.3) * h
    dome = np.clip(1 - ((v - cy) ** 2 + (u - cx) ** 2) / r**2, 0, None)
    z = z - rng.uniform(0.02, 0.07) * np.sqrt(dome)
    if rng.random() < 0.5:
        z[: h // 5, : w // 5] -= rng.uniform(0.01, 0.04)
    z = z + rng.normal(0, rng.uniform(0, 2e-3), shape)
    z = np.round(z, 3) if rng.random() < 0.5 else z  # a millimetre-quantised sensor: many equal values
    z[rng.random(shape) < rng.uniform(0, 0.3)] = 0.0
    if rng.random() < 0.2:
        z[rng.random(shape) < 0.01] = np.nan
    return z.astype(np.float32 if rng.random() < 0.5 else np.float64)


def test_median_is_numpys():
    rng = np.random.default_rng(0)
    for n in [2, 3, 4, 5, 10, 11, 1000, 1001]:
        for _ in range(20):
            x = rng.normal(size=n)
            if rng.random() < 0.3:
                x = np.round(x, 1)  # ties
            if rng.random() < 0.2:
                x[rng.integers(0, n)] = np.nan
            assert _same(fd._median(x), np.median(x)), (n, x[:5])
    for x in [np.array([]), np.array([1.5]), np.array([np.nan]), np.array([3.0, 3.0])]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the empty slice's mean
            assert _same(fd._median(x), np.median(x))


def test_table_heights_is_the_previous_fit():
    """Bit for bit on synthetic tables (ties, holes, NaN, boxes) at strides 1, 2, 4, for any
    iteration count (the early stop refits nothing the loop would change)."""
    rng = np.random.default_rng(1)
    for t in range(24):
        d = _synthetic_depth(rng)
        for stride in ((1, 2, 4) if t < 4 else (2, 4)):
            for it in ((1, 3, 5, 8) if t < 4 else (5,)):
                assert _same(fd.table_heights(d, stride=stride, iterations=it), _table_heights_reference(d, stride, it)), (t, stride, it)
    assert _same(fd.table_heights(np.zeros((60, 80))), _table_heights_reference(np.zeros((60, 80))))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_masked_statistics_are_the_row_gathers(dtype):
    """float64 (the gate's colours) and float32 (the consistency check's Lab), any mask size,
    values of very different scales (a running sum in float32 rounds at every step)."""
    rng = np.random.default_rng(2)
    for _ in range(30):
        img = (rng.integers(0, 256, (60, 80, 3)) * rng.choice([1 / 255.0, 1.0, 1e3])).astype(dtype)
        mask = rng.random((60, 80)) < rng.uniform(0.0005, 1)
        mask[int(rng.integers(0, 60)), int(rng.integers(0, 80))] = True
        mean, var = raster.masked_mean_var(raster.channel_planes(img), mask)
        assert mean.dtype == var.dtype == dtype
        assert _same(mean, img[mask].mean(axis=0)) and _same(var, img[mask].var(axis=0))
        assert _same(np.sqrt(var), img[mask].std(axis=0))
        assert _same(raster.masked_mean_var(raster.channel_planes(img), mask, var=False)[0], img[mask].mean(axis=0))


@pytest.fixture(scope="module")
def frames():
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    rng = np.random.default_rng(12)
    out = [render_scene(Phantom(0.40 + 0.05 * k, -0.03 + 0.02 * k, 0.5 * k), rng) for k in range(3)]
    rgb, depth = out[0]
    bare = depth.copy()  # no phantom: the descriptor's empty branches
    bare[depth < np.median(depth[depth > 0]) - 0.006] = 0.0
    return out + [(rgb, bare)]


def test_frame_features_are_the_previous_ones(frames):
    """Rendered frames (and one without its phantom): the descriptor and the features to the bit."""
    cfg = fo.FrameOODConfig()
    for rgb, depth in frames:
        col, d = fd.subsample(rgb, depth, cfg.stride)
        ht = _table_heights_reference(d, stride=2)
        assert _same(fd.table_heights(d, stride=2), ht)
        assert _same(fd.descriptor_of(col, ht, 2), _descriptor_reference(col, ht))
        colour, _ = fo.block_mean(col, np.ones(d.shape, bool), cfg.rows, cfg.cols)
        ok = np.isfinite(ht)
        hm, counts = fo.block_mean(np.where(ok, ht, 0.0)[..., None], ok, cfg.rows, cfg.cols)
        height = cfg.depth_scale * np.where(counts > 0, hm[..., 0], 0.0)
        want = np.concatenate([colour.ravel(), height.ravel(), _descriptor_reference(col, ht)])
        assert _same(fo.frame_features(rgb, depth, cfg), want)


def _largest_region_reference(mask):
    """core/raster.largest_region as it was (OpenCV's statistics of every region)."""
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(np.asarray(mask).astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = (int(v) for v in stats[k, :4])
    return labels[y:y + h, x:x + w] == k, (y, y + h, x, x + w)


def test_largest_region_is_opencvs():
    """Random blobs, equal-area ties (the lowest label wins), one pixel, empty and full masks,
    regions touching the border: the same mask and box as OpenCV's statistics give."""
    import cv2

    rng = np.random.default_rng(3)
    masks = [np.zeros((30, 40), bool), np.ones((30, 40), bool), np.eye(30, 40, dtype=bool)]
    one = np.zeros((30, 40), bool)
    one[29, 39] = True
    tie = np.zeros((30, 40), bool)
    tie[2:5, 30:33] = tie[20:23, 3:6] = True  # two 3x3 squares: the first in scan order
    masks += [one, tie]
    for _ in range(60):
        shape = (int(rng.integers(5, 120)), int(rng.integers(5, 160)))
        blur = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), float(rng.uniform(0.5, 4)))
        masks.append(blur > np.quantile(blur, rng.uniform(0.3, 0.99)))
    for m in masks:
        got, want = raster.largest_region(m), _largest_region_reference(m)
        assert (got is None) == (want is None)
        if got is not None:
            assert got[1] == want[1] and np.array_equal(got[0], want[0])
