"""Masks of median-filtered height maps without filtering the whole frame (pure numpy + OpenCV).

The perception checks median-filter a height map, keep what stands above a level and take the
largest connected region; only that region's box needs the filtered values. Shapes: ``values``
(H, W) float32, boxes (y0, y1, x0, x1) with y1, x1 exclusive. Also the depth's hole filling of
:func:`deepmp_edge.safety.scene.scene_from_depth` (:func:`fill_holes`), on the invalid pixels only, and the per-channel mean and sd of an
image's masked pixels (:func:`masked_mean_var`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["median_above", "median_window", "largest_region", "fill_holes", "fill_holes_dense", "channel_planes",
           "masked_mean_var"]


def median_above(values: np.ndarray, level: float, ksize: int) -> np.ndarray:
    """``cv2.medianBlur(values, ksize) > level`` (H, W) bool, for float32 ``values`` (H, W), without
    the median: a median of ksize^2 values is above ``level`` exactly when more than half of them
    are, so the mask is a box count of ``values > level`` over the median filter's replicated
    border."""
    import cv2

    count = cv2.boxFilter((np.asarray(values) > level).astype(np.uint8), -1, (ksize, ksize), normalize=False,
                          borderType=cv2.BORDER_REPLICATE)
    return count > (ksize * ksize) // 2


def median_window(values: np.ndarray, ksize: int, box: tuple) -> np.ndarray:
    """``cv2.medianBlur(values, ksize)`` (H, W) float32 read on ``box`` only: filtered on the box
    grown by ``ksize // 2`` (clipped to the frame, whose border is then the frame's own), the same
    values as filtering the whole frame. Shape (y1 - y0, x1 - x0)."""
    import cv2

    r = ksize // 2
    y0, y1, x0, x1 = box
    e = (max(y0 - r, 0), min(y1 + r, values.shape[0]), max(x0 - r, 0), min(x1 + r, values.shape[1]))
    out = cv2.medianBlur(np.ascontiguousarray(values[e[0]:e[1], e[2]:e[3]]), ksize)
    return out[y0 - e[0]:y1 - e[0], x0 - e[2]:x1 - e[2]]


def largest_region(mask: np.ndarray) -> tuple[np.ndarray, tuple] | None:
    """The largest 8-connected region of a bool mask (H, W): (its mask cropped to its bounding box,
    the box), or None when the mask is empty (ties: the lowest label, OpenCV's scan order).

    OpenCV's labels (``connectedComponents``, the same labelling as ``connectedComponentsWithStats``),
    the areas from one ``np.bincount`` and the box from the region's rows and columns: the
    statistics OpenCV computes for every region cost about 8x the labelling on a mostly empty frame."""
    import cv2

    n, labels = cv2.connectedComponents(np.asarray(mask).astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(np.bincount(labels.reshape(-1), minlength=n)[1:]))
    region = labels == k
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    y, y_end, x, x_end = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    return region[y:y_end, x:x_end], (y, y_end, x, x_end)


def fill_holes(depth: np.ndarray, max_radius_px: int = 24) -> np.ndarray:
    """Fill invalid (0) depth pixels with the nearest surface towards the camera, (H, W).

    Each pass gives an invalid pixel the smallest valid depth in its 5x5 neighbourhood (the
    higher of the surfaces around a hole: the conservative choice for collision checks, and no
    hole through the phantom for the contact checks); holes wider than ``2 * max_radius_px``
    stay partly invalid.

    The passes visit the invalid pixels only (a 5x5 minimum gathered at each, all of a pass's
    fills applied together): the same values as eroding the whole frame once per pass, in a
    fraction of the time (a few thousand invalid pixels of 307 200).
    """
    d = np.array(depth, dtype=np.float32)  # a copy
    h, w = d.shape
    to = np.flatnonzero(d <= 0)  # the holes, flat indices of the output (one pass, no 2-D nonzero)
    if len(to) == 0:
        return d
    if not np.all(np.isfinite(d)):
        return fill_holes_dense(d, max_radius_px)
    big = np.float32(1e6)
    wp = w + 4
    padded = np.full((h + 4, wp), big, dtype=np.float32)  # outside the frame: no surface (erode's border)
    padded[2:-2, 2:-2] = d
    flat_p = padded.reshape(-1)
    at = to + (to // w) * 4 + (2 * wp + 2)  # the same holes in the padded frame (row y: y * wp + x + 2 wp + 2)
    flat_p[at] = big
    offsets = (np.arange(-2, 3)[:, None] * wp + np.arange(-2, 3)[None, :]).reshape(-1)
    out = d.reshape(-1)
    for _ in range(max(1, max_radius_px // 2)):
        if len(at) == 0:
            break
        nearest = flat_p[at + offsets[0]]
        for o in offsets[1:]:
            np.minimum(nearest, flat_p[at + o], out=nearest)
        fill = nearest < big
        flat_p[at[fill]] = nearest[fill]
        out[to[fill]] = nearest[fill]
        at, to = at[~fill], to[~fill]
    return d


def fill_holes_dense(d: np.ndarray, max_radius_px: int) -> np.ndarray:
    """:func:`fill_holes` by eroding the whole frame per pass (kept for frames with non-finite values)."""
    import cv2

    big = np.float32(1e6)
    kernel = np.ones((5, 5), np.uint8)
    for _ in range(max(1, max_radius_px // 2)):
        hole = d <= 0
        if not hole.any():
            break
        nearest = cv2.erode(np.where(hole, big, d), kernel)
        fill = hole & (nearest < big)
        d[fill] = nearest[fill]
    return d


def channel_planes(image: np.ndarray) -> list[np.ndarray]:
    """The channels of an (H, W, C) image as C contiguous (H, W) planes (for :func:`masked_mean_var`)."""
    return list(np.ascontiguousarray(np.moveaxis(np.asarray(image), -1, 0)))


def masked_mean_var(planes: list[np.ndarray], mask: np.ndarray, var: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """``x.mean(axis=0)`` and ``x.var(axis=0)`` of ``x = image[mask]`` (N, C), the same numbers,
    from the image's :func:`channel_planes` and a bool ``mask`` (H, W)
    (``x.std(axis=0)`` is ``np.sqrt`` of the variance, as numpy takes it).

    numpy sums the columns of a C-ordered (N, C) array row after row: one addition after another,
    in the data's own precision (``np.cumsum``'s order, not the pairwise sum of a 1-D array), then
    divides by the count as an integer scalar into that precision; the variance sums the squared
    deviations from that mean the same way. Here: one contiguous gather per channel instead of the
    (N, C) row gather, and N-step sums without numpy's C-wide inner loops (about 4x faster).
    Returns (mean (C,), variance (C,) or None with ``var=False``), in the planes' dtype.
    """
    vals = [p[mask] for p in planes]
    n = np.intp(len(vals[0]))
    if n == 0:  # numpy's own answer (NaN, with its warning)
        x = np.stack(vals, axis=1)
        return x.mean(axis=0), (x.var(axis=0) if var else None)
    dt = vals[0].dtype
    mean = np.array([np.cumsum(v)[-1] for v in vals], dtype=dt)
    np.true_divide(mean, n, out=mean, casting="unsafe")
    if not var:
        return mean, None
    out = np.empty(len(vals), dtype=dt)
    for k, v in enumerate(vals):
        dev = v - mean[k]
        np.square(dev, out=dev)
        out[k] = np.cumsum(dev)[-1]
    np.true_divide(out, n, out=out, casting="unsafe")
    return mean, out
