"""The frame OOD gate's descriptor of an RGB-D frame: the table's height map and a summary of the
object on it, wherever it lies (:func:`frame_descriptor`); the gate itself is
:mod:`deepmp_edge.core.frame_ood`. Pure numpy (OpenCV for connected regions), no I/O.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.order_stats import quantile
from deepmp_edge.core.raster import channel_planes, largest_region, masked_mean_var, median_above

__all__ = ["HEIGHT_LEVELS", "OBJECT_HEIGHT", "COMPONENT_HEIGHT", "AREA_FLOOR", "N_DESCRIPTOR", "DESCRIPTOR_SD_FLOOR",
           "DESCRIPTOR_NAMES", "DOME_FEATURES", "dome_index", "table_heights", "frame_descriptor", "largest_object", "subsample", "descriptor_of"]


#: Height levels (metres above the table) of the descriptor's area profile.
HEIGHT_LEVELS = (0.004, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07)
#: Pixels at least this high (metres) are the "object" whose colour the descriptor summarises.
OBJECT_HEIGHT = 0.02
#: The descriptor's object is the largest connected region higher than this (metres): the phantom,
#: not the distractor boxes (up to 4 cm high in training) or the gripper elsewhere in the frame.
COMPONENT_HEIGHT = 0.008
#: Floor of the descriptor's area shares (version 2): 3e-4 is 23 pixels of the 240 x 320 frame, so
#: a few flying pixels or the nipple's tip above a level do not count (version 1 floored at 1e-5:
#: 1-2 pixels of a 64 mm dome above 70 mm made a validation frame score 9.7, issue 10).
AREA_FLOOR = 3e-4
N_DESCRIPTOR = len(HEIGHT_LEVELS) + 14
#: The name of each descriptor value, in order (:func:`frame_descriptor`): "area > 4 mm" ... the
#: area profile, the object's colour, the table's colour, the shares and the object's top.
DESCRIPTOR_NAMES = (*(f"area > {round(1000 * t)} mm" for t in HEIGHT_LEVELS),
                    "object R", "object G", "object B", "object R sd", "object G sd", "object B sd",
                    "object luminance p5", "object luminance p50", "table R", "table G", "table B",
                    "invalid depth share", "dark share", "object top")

#: The descriptor values (:data:`DESCRIPTOR_NAMES`) the frame gate's ``dome`` statistic
#: (:mod:`deepmp_edge.core.frame_ood`) models jointly: the
#: largest object's area profile up to 60 mm (the 70 mm share is floored on nearly every training
#: frame, so a few pixels above it would decide alone), its top, mean colour and median luminance,
#: and the frame's invalid-depth share (a taller, darker dome seen with more holes).
DOME_FEATURES = ("area > 4 mm", "area > 10 mm", "area > 20 mm", "area > 30 mm", "area > 40 mm", "area > 50 mm",
                 "area > 60 mm", "object top", "object R", "object G", "object B", "object luminance p50",
                 "invalid depth share")


def dome_index(names: tuple[str, ...] = DOME_FEATURES) -> np.ndarray:
    """Indices (into the descriptor, :data:`DESCRIPTOR_NAMES`) of the named values, shape (m,)."""
    unknown = [n for n in names if n not in DESCRIPTOR_NAMES]
    if unknown:
        raise ValueError(f"dome features: unknown descriptor values {unknown}")
    return np.array([DESCRIPTOR_NAMES.index(n) for n in names], np.int64)


def table_heights(depth: np.ndarray, stride: int = 4, iterations: int = 5) -> np.ndarray:
    """Height of every pixel above the table, from the depth image alone.

    The table is a plane, so its inverse depth is linear in the pixel coordinates (pinhole
    camera): ``1/z = a u + b v + c``, fitted by least squares on every ``stride``-th valid pixel
    and refitted ``iterations`` times on the pixels within max(4 mm, 2.5 MAD) of the plane (the
    phantom, boxes and holes drop out). The height is the plane's depth minus the pixel's, along
    the optical axis (the home camera looks nearly straight down).

    Parameters
    ----------
    depth : array, shape (H, W), metres, 0 or non-finite where invalid

    Returns
    -------
    heights : array, shape (H, W), metres (NaN where the depth is invalid; all NaN when fewer
        than 100 pixels are valid)
    """
    d = np.asarray(depth, dtype=float)
    if d.ndim != 2:
        raise ValueError(f"depth: expected shape (H, W), got {d.shape}")
    h, w = d.shape
    ok = np.isfinite(d) & (d > 0)
    out = np.full(d.shape, np.nan)
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    sub = ok[::stride, ::stride]
    if sub.sum() < 100:
        return out
    u, v, z = us[sub].astype(float) / w, vs[sub].astype(float) / h, d[::stride, ::stride][sub]
    a = np.stack([u, v, np.ones_like(u)], axis=1)
    inv = 1.0 / z  # once (each iteration fits the kept ones' inverse depths)
    keep = np.ones(len(z), bool)
    coef = np.zeros(3)
    for _ in range(iterations):
        if keep.sum() < 50:
            break
        coef, *_ = np.linalg.lstsq(a[keep], inv[keep], rcond=None)
        zp = 1.0 / np.maximum(a @ coef, 1e-6)
        r = zp - z
        rk = r[keep]
        mad = float(_median(np.abs(rk - _median(rk))))
        new = np.abs(r) < max(0.004, 2.5 * 1.4826 * mad)
        if np.array_equal(new, keep):  # converged: every further iteration refits the same pixels
            break
        keep = new
    uu, vv = np.arange(w)[None, :], np.arange(h)[:, None]  # broadcast: the same numbers as a full grid
    plane = 1.0 / np.maximum(coef[0] * uu / w + coef[1] * vv / h + coef[2], 1e-6)
    plane -= d
    return np.where(ok, plane, out)


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D float array, the same value: the middle order statistic(s) of one
    partition (and their mean, as numpy takes it), NaN when ``x`` holds one (the partition's
    last place, as numpy checks), without np.median's general-axis bookkeeping."""
    n = len(x)
    if n < 2:
        return np.median(x)
    k = n // 2
    kth = (k, n - 1) if n % 2 else (k - 1, k, n - 1)
    part = np.partition(x, kth)
    if np.isnan(part[-1]):
        return np.nan
    return np.mean(part[k:k + 1] if n % 2 else part[k - 1:k + 1])


def frame_descriptor(rgb: np.ndarray, depth: np.ndarray, stride: int = 2, version: int = 2) -> np.ndarray:
    """Where-ever-it-is summary of the object on the table (invariant to its position and yaw).

    ``version`` 2 (the default): the *object* is the largest connected region higher than
    :data:`COMPONENT_HEIGHT` (:func:`largest_object`: the phantom, not a distractor box or the
    gripper elsewhere in the frame); version 1 (format-1 statistics files): every pixel.

    - area profile: log10 of the share of valid pixels of the object higher than each of
      :data:`HEIGHT_LEVELS` above the table (a dome's cross sections shrink smoothly; a box is
      flat-topped; a bare table has none), floored at :data:`AREA_FLOOR` (version 1: 1e-5)
      (``len(HEIGHT_LEVELS)`` values);
    - the object's pixels at least :data:`OBJECT_HEIGHT` high: mean and sd of R, G, B, and the
      5 % and 50 % quantiles of their luminance (the areola and nipple are the darkest part), 8 values;
    - the table (pixels within 3 mm of it): mean R, G, B, 3 values; the share of invalid depth,
      the share of the image that is dark (luminance < 0.12: gripper tips, shadows), and the 99th
      percentile of the object's height (version 1: of every pixel's; m), 3 values.

    Why version 2 (issue 10): the in-domain frames the version-1 gate refused were refused by
    the descriptor, because a distractor box 2-4 cm high (training draws up to two) joined the
    object's colour statistics (A_008 of data/rtp-rgbd: a purple box, object green sd 4 sd off,
    score 5.21 > 5.14).

    Parameters
    ----------
    rgb : array, shape (H, W, 3), uint8; depth : array, shape (H, W), metres
    stride : int, subsampling of the frame first

    Returns
    -------
    descriptor : array, shape (:data:`N_DESCRIPTOR`,), float64
    """
    col, d = subsample(rgb, depth, stride)
    return (_descriptor if version == 2 else _descriptor_v1)(col, table_heights(d, stride=2))


def largest_object(ht: np.ndarray, level: float = COMPONENT_HEIGHT) -> np.ndarray:
    """Mask (H, W) of the largest connected region standing more than ``level`` above the table.

    The height map is median-filtered (3 x 3) first, so a flying pixel neither joins two objects
    nor stands alone; the mask keeps only pixels with a valid height. All False when nothing
    stands on the table.

    Parameters
    ----------
    ht : array, shape (H, W), metres above the table, NaN where invalid (:func:`table_heights`)
    """
    ok = np.isfinite(ht)
    out = np.zeros(ht.shape, bool)
    region = largest_region(median_above(np.where(ok, ht, 0.0).astype(np.float32), level, 3))
    if region is None:
        return out
    mask, (y0, y1, x0, x1) = region
    out[y0:y1, x0:x1] = mask & ok[y0:y1, x0:x1]
    return out


def _descriptor(col: np.ndarray, ht: np.ndarray) -> np.ndarray:
    ok = np.isfinite(ht)
    n_ok = max(int(ok.sum()), 1)
    hv = np.where(ok, ht, -1.0)
    big = largest_object(ht)  # the phantom (distractor boxes and the gripper are other regions)
    hb = hv[big]  # the object's heights (every other pixel counts as below every level)
    profile = [np.log10(max(np.count_nonzero(hb > t) / n_ok, AREA_FLOOR)) for t in HEIGHT_LEVELS]
    lum = col @ np.array([0.299, 0.587, 0.114])
    obj = big & (hv >= OBJECT_HEIGHT)
    planes = None
    if obj.sum() >= 20:
        planes = channel_planes(col)
        ol = lum[obj]
        mean, var = masked_mean_var(planes, obj)  # col[obj].mean(axis=0), .var(axis=0)
        colour = [*mean, *np.sqrt(var), float(quantile(ol, 0.05)), float(quantile(ol, 0.5))]
    else:  # no object: the colour of "nothing", far from any phantom's
        colour = [0.0] * 8
    tab = ok & (np.abs(hv) < 0.003)
    if tab.sum() >= 20:
        table = list(masked_mean_var(channel_planes(col) if planes is None else planes, tab, var=False)[0])
    else:
        table = [0.0, 0.0, 0.0]
    top = float(quantile(ht[big], 0.99)) if big.sum() >= 20 else 0.0
    # the shares as np.mean of the bools takes them: the exact counts over the size
    extra = [1.0 - np.count_nonzero(ok) / ok.size, np.count_nonzero(lum < 0.12) / lum.size, top]
    return np.array([*profile, *colour, *table, *extra], dtype=float)


def _descriptor_v1(col: np.ndarray, ht: np.ndarray) -> np.ndarray:
    """The format-1 descriptor: the "object" is every pixel higher than :data:`OBJECT_HEIGHT`
    (distractor boxes up to 4 cm high and the gripper join the phantom's colour and area)."""
    ok = np.isfinite(ht)
    n_ok = max(int(ok.sum()), 1)
    hv = np.where(ok, ht, -1.0)
    profile = [np.log10(max(np.sum(hv > t) / n_ok, 1e-5)) for t in HEIGHT_LEVELS]
    lum = col @ np.array([0.299, 0.587, 0.114])
    obj = hv >= OBJECT_HEIGHT
    if obj.sum() >= 20:
        oc = col[obj]
        ol = lum[obj]
        colour = [*oc.mean(axis=0), *oc.std(axis=0), float(quantile(ol, 0.05)), float(quantile(ol, 0.5))]
    else:
        colour = [0.0] * 8
    tab = ok & (np.abs(hv) < 0.003)
    table = list(col[tab].mean(axis=0)) if tab.sum() >= 20 else [0.0, 0.0, 0.0]
    top = float(quantile(ht[ok], 0.99)) if ok.any() else 0.0
    extra = [1.0 - ok.mean(), float(np.mean(lum < 0.12)), top]
    return np.array([*profile, *colour, *table, *extra], dtype=float)


#: Floor on each descriptor feature's sd (its resolution): log10 area shares, colours in [0, 1],
#: shares, metres. A feature that never varies in training (no training dome reaches 7 cm) must
#: not turn one noisy pixel into a refusal.
DESCRIPTOR_SD_FLOOR = np.array([0.05] * len(HEIGHT_LEVELS) + [0.02] * 14)
DESCRIPTOR_SD_FLOOR[-3:] = (0.005, 0.005, 0.002)


def subsample(rgb: np.ndarray, depth: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb: expected shape (H, W, 3), got {img.shape}")
    d = np.asarray(depth)
    if d.shape != img.shape[:2]:
        raise ValueError(f"depth: expected shape {img.shape[:2]}, got {d.shape}")
    d = d[::stride, ::stride].astype(float)  # the kept pixels only in float64 (the same values)
    col = img[::stride, ::stride].astype(float)
    if img.dtype == np.uint8:
        col /= 255.0
    return col, d


def descriptor_of(col: np.ndarray, ht: np.ndarray, version: int = 2) -> np.ndarray:
    """The descriptor of a subsampled frame (:func:`subsample`) and its heights (:func:`table_heights`)."""
    return (_descriptor if version == 2 else _descriptor_v1)(col, ht)
