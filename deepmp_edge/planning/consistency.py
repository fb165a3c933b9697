"""Does the colour image show the scene the depth image measured? Pure checks, no learning.

The planner takes its geometry from the depth and its trajectory from the image; if the two
come from different scenes (a stale frame, a swapped topic, a wrong file) the model plans in the
image's world while the safety stage checks the depth's, so a contact can land anywhere. Two
refusals, both :class:`InconsistentFrame` (a :class:`~deepmp_edge.core.errors.Refusal`, exit 3,
worded "out of distribution"):

1. :func:`texture_stats` -- a uniform or texture-free image (a plain grey frame, a lens cap, a
   dead sensor) carries no scene: refused when its grey-level spread is below
   ``min_grey_std`` or fewer than ``min_texture_fraction`` of its pixels have any
   local contrast (|Laplacian| > ``laplacian_level``). Rendered and real frames have sensor
   noise and table grain everywhere (measured on rendered frames: std >= 7, fraction >= 0.77).
2. :func:`consistency` -- the nipple seen in the IMAGE (the darkest blob at the areola's scale,
   a difference of Gaussians, searched within ``search_margin`` pixels of the depth's dome
   but off its rim, and located from the image alone) must project onto the top of the dome
   seen in the DEPTH (centroid of the pixels within ``apex_band`` of its highest point),
   within ``max_nipple_offset`` metres at the apex's range. Measured on 12 rendered frames:
   at most 6 px (about 5 mm) for matching pairs, at least 24 px (about 20 mm) for 24 pairs of
   one scene's image with another's depth; on 24 generated dataset frames (distractors, gripper,
   areola-free phantoms) no false refusal. On the 645 frames of ``data/rtp-rgbd`` and
   ``data/heldout/rtp-rgbd`` (generator 2.1) the search took the dome's dark shaded rim for the
   areola on 6 frames (blob 20-24 grey levels, 24-45 mm off the apex: 9 false refusals in all);
   with a band of ``rim_band`` pixels either side of the outline left out, 5 remain (0.8 %: three
   skin-toned phantoms on a skin-toned table with a faint areola, two rim blobs), and 102 of 207
   image/depth pairs of scenes whose nipples lie more than 20 mm apart are still refused (the
   pairs that pass fall back to the body test). A phantom without a confidently visible areola
   (blob weaker than ``min_blob_contrast``) is checked by its body instead: the image over the
   dome must differ in colour from the table ring around it (``min_body_contrast``) -- unless
   its faint blob lies within ``faint_offset`` of the apex: a faint areola where the depth has
   its top confirms the pair. Two of the five false refusals on the 645 frames were such
   phantoms on a table of their own colour (body 0.113-0.115; faint blob 14.6-18.9 grey levels,
   3.7-5.1 mm from the apex); on 240 random image/depth pairs of those frames whose nipples lie
   more than 20 mm apart, 126 are refused with the rule and without it (with 12 mm instead of 6
   one pair fewer). A confident blob off the apex that is weak (below ``shading_contrast``) and
   of the skin's own hue (rg-chromaticity contrast below ``min_areola_chroma``) is shading or
   mottling of an areola-free phantom, not another scene's areola: the faint and body tests
   decide instead. Such blobs (20-23 grey levels, 28-35 mm off, chromaticity 0.08-1.03) were
   the other 2 false refusals of the 645 frames and 3 of 400 fresh frames (seed 81001); the
   mismatched pairs' off-apex blobs are stronger or of another hue (57 of 58 kept); 125 of the
   240 pairs are refused with both rules (126 without).

3. the phantom's colour: skin-toned silicone is redder than it is blue; the mean red/blue ratio
   over the depth's dome is 1.22-1.41 on 36 rendered and generated frames (all skin tones of the
   training and shift domains) and 0.71-0.82 once the channels are swapped, so below
   ``min_red_blue`` the frame is refused as a ``bgr8`` image passed as ``rgb8``.

Every threshold is a field of :class:`~deepmp_edge.planning.config.ConsistencyConfig`
(``PlanningConfig.consistency``, recorded in every plan).

Shapes: ``rgb`` (H, W, 3) uint8 RGB; ``depth`` (H, W) float metres, 0 invalid.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.background import Background
from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.order_stats import median, percentile
from deepmp_edge.planning.config import ConsistencyConfig
from deepmp_edge.core.raster import channel_planes, masked_mean_var, median_window
from deepmp_edge.planning.perception import OBJECT_HEIGHT, DepthHeights, depth_heights, height_map

__all__ = ["InconsistentFrame", "TextureStats", "Consistency", "texture_stats", "consistency", "check_frame_consistency"]

_DEFAULT = ConsistencyConfig()


class InconsistentFrame(Refusal):
    """The colour image does not show the scene the depth measured, or shows no scene at all."""

    def __init__(self, reason: str):
        super().__init__(f"out of distribution: {reason}")
        self.reason = reason


@dataclass(frozen=True)
class TextureStats:
    """grey_std: grey-level standard deviation; texture_fraction: share of pixels with local contrast."""

    grey_std: float
    texture_fraction: float

    def texture_free(self, config: ConsistencyConfig = _DEFAULT) -> bool:
        return self.grey_std < config.min_grey_std or self.texture_fraction < config.min_texture_fraction


@dataclass(frozen=True)
class Consistency:
    """Image vs depth: nipple pixel (u, v) in the image (None if no visible blob), dome apex pixel,
    their offset in metres at the apex's range, the blob's contrast, the body contrast, the
    mean red/blue ratio over the dome, the offset of the darkest blob whatever its contrast
    (``candidate_offset``: where a faint areola is), and the confident blob's chromaticity
    contrast to its surroundings (``blob_chroma``)."""

    nipple_pixel: np.ndarray | None
    apex_pixel: np.ndarray
    offset: float | None
    blob_contrast: float
    body_contrast: float
    red_blue: float = 1.3
    candidate_offset: float | None = None
    blob_chroma: float = float("inf")

    def shading(self, config: ConsistencyConfig = _DEFAULT) -> bool:
        """The confident blob lies off the apex but is weak and has the skin's own hue: shading
        or mottling of an areola-free phantom, not another scene's areola."""
        return (self.nipple_pixel is not None and self.offset is not None and self.offset > config.max_nipple_offset
                and self.blob_contrast < config.shading_contrast and self.blob_chroma < config.min_areola_chroma)

    def consistent(self, config: ConsistencyConfig = _DEFAULT) -> bool:
        if self.nipple_pixel is not None and not self.shading(config):
            return self.offset is not None and self.offset <= config.max_nipple_offset
        if self.candidate_offset is not None and self.candidate_offset <= config.faint_offset:
            return True  # a faint areola where the depth has its top
        return self.body_contrast >= config.min_body_contrast


def _grey(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)


def texture_stats(rgb: np.ndarray, config: ConsistencyConfig = _DEFAULT, grey: np.ndarray | None = None) -> TextureStats:
    """Grey-level spread and the share of pixels with local contrast of an image (H, W, 3)
    (``grey``: its :func:`_grey` levels when the caller has them)."""
    import cv2

    g = _grey(rgb) if grey is None else grey
    lap = np.abs(cv2.Laplacian(g, cv2.CV_32F))
    # the share as np.mean of the bools takes it: the exact count over the size, one rounding
    return TextureStats(float(g.std()), float(np.count_nonzero(lap > config.laplacian_level) / lap.size))


def _dome(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float, apex_band: float):
    """(mask (H, W) of the largest raised object, apex pixel (2,), apex range m, above-apex mask) or None,
    on the whole frame (:func:`_dome_window`, which the check uses, computes the same on the
    object's window).

    The above-apex mask marks what is well above the dome or unmeasured (the gripper fingers in
    front of the camera): no nipple is searched there.
    """
    import cv2

    h = height_map(depth, intr, extrinsics, table_height)
    hf = cv2.medianBlur(np.nan_to_num(h, nan=0.0).astype(np.float32), 5)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((hf > OBJECT_HEIGHT).astype(np.uint8))
    if n <= 1:
        return None
    mask = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    top = float(percentile(hf[mask], 99.5))
    v, u = np.nonzero(mask & (hf > top - apex_band))
    apex = np.array([u.mean(), v.mean()])
    rng = float(median(depth[v, u][depth[v, u] > 0])) if np.any(depth[v, u] > 0) else float(median(depth[depth > 0]))
    holes = cv2.morphologyEx((~np.isfinite(h)).astype(np.uint8), cv2.MORPH_OPEN, np.ones((9, 9), np.uint8))
    above = (holes > 0) | (hf > top + 0.02)
    return mask, apex, rng, cv2.dilate(above.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)


def _dome_window(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float, apex_band: float,
          margin: int = 0, heights: DepthHeights | None = None):
    """(mask, apex pixel (2,), apex range m, above-apex mask, window) or None, where the window
    (y0, y1, x0, x1) is the largest raised object's bounding box grown by ``margin`` pixels
    (clipped to the image) and both masks are cropped to it (nothing outside lies within
    ``margin`` of the dome: every later step reads the window only).

    The above-apex mask marks what is well above the dome or unmeasured (the gripper fingers in
    front of the camera): no nipple is searched there. Its opening (9 x 9) and dilation (15 x 15)
    are computed on the window grown by 16 pixels more, so the cropped result equals the
    full-frame one.
    """
    import cv2

    geo = (depth_heights(depth, intr, extrinsics, table_height) if heights is None
           else heights.check(depth, table_height))
    h, h32, region = geo.heights, geo.filled, geo.dome  # the largest object of the 5 x 5 median-filtered heights
    if region is None:
        return None
    obj, (y, y_end, x, x_end) = region
    rows, cols = h.shape
    win = (max(y - margin, 0), min(y_end + margin, rows), max(x - margin, 0), min(x_end + margin, cols))
    ext = (max(win[0] - 16, 0), min(win[1] + 16, rows), max(win[2] - 16, 0), min(win[3] + 16, cols))
    mask_e = np.zeros((ext[1] - ext[0], ext[3] - ext[2]), bool)
    mask_e[y - ext[0]:y_end - ext[0], x - ext[2]:x_end - ext[2]] = obj
    hf_e = median_window(h32, 5, ext)
    top = float(percentile(hf_e[mask_e], 99.5))
    v, u = np.nonzero(mask_e & (hf_e > top - apex_band))
    v, u = v + ext[0], u + ext[2]
    apex = np.array([u.mean(), v.mean()])
    rng = float(median(depth[v, u][depth[v, u] > 0])) if np.any(depth[v, u] > 0) else float(median(depth[depth > 0]))
    holes = cv2.morphologyEx((~np.isfinite(h[ext[0]:ext[1], ext[2]:ext[3]])).astype(np.uint8), cv2.MORPH_OPEN,
                             np.ones((9, 9), np.uint8))
    above = cv2.dilate(((holes > 0) | (hf_e > top + 0.02)).astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    inner = (slice(win[0] - ext[0], win[1] - ext[0]), slice(win[2] - ext[2], win[3] - ext[2]))
    return mask_e[inner], apex, rng, above[inner], win


def _outline_distances(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean distance (px) of every pixel outside ``mask`` (H, W) to it, and of every pixel
    inside to the outside: both (H, W) float32, 0 on the other side. ``outside <= r`` is the mask
    dilated by a disk of radius r, ``inside > r`` the mask eroded by it (two O(H W) transforms
    instead of one large elliptical dilation per radius, 45 -> 9 ms per frame)."""
    import cv2

    m = mask.astype(np.uint8)
    return (cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE),
            cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))


def _init_lab() -> None:
    import cv2

    cv2.cvtColor(np.zeros((1, 1, 3), np.uint8), cv2.COLOR_RGB2LAB)


#: OpenCV builds its 8-bit Lab tables on the first RGB -> Lab conversion (about 90 ms of a cold
#: ``deepmp-edge plan``; 0.2 ms warm). A thread started when this module is imported builds them
#: while the rest of the start-up (imports, the zoo's sessions) runs on the main thread;
#: :func:`_body_contrast` waits for it before its own conversion, so only that thread ever builds
#: them (the values are OpenCV's own either way). Not a daemon: a process that exits sooner waits
#: for it (a daemon thread still inside OpenCV at exit aborts the process); a fork waits for it
#: too (a child forked mid-build would inherit half-built tables and OpenCV's locks).
_LAB_TABLES = threading.Thread(target=_init_lab, name="deepmp-edge-lab-tables")
_LAB_TABLES.start()
os.register_at_fork(before=_LAB_TABLES.join)


def _body_contrast(rgb: np.ndarray, outside: np.ndarray, inside: np.ndarray) -> float:
    """Colour distance (Lab, pooled-std units) between the dome's inside and the table ring around
    it; ``outside``, ``inside`` from :func:`_outline_distances`."""
    import cv2

    inner = inside > 6
    ring = (outside > 5) & (outside <= 20)
    if inner.sum() < 20 or ring.sum() < 20:
        return 0.0
    _LAB_TABLES.join()
    lab = channel_planes(cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2LAB).astype(np.float32))
    (ma, va), (mb, vb) = masked_mean_var(lab, inner), masked_mean_var(lab, ring)  # lab[mask].mean / .var (axis 0)
    pooled = np.sqrt((va + vb) / 2) + 1.0
    return float(np.linalg.norm((ma - mb) / pooled))


def _chroma_contrast(rgb: np.ndarray, u: int, v: int) -> float:
    """100 x the rg-chromaticity distance between a disc of 6 px around pixel (u, v) and the ring
    12-24 px around it (shading darkens the skin without changing its hue; an areola changes it)."""
    h, w = rgb.shape[:2]
    y0, y1, x0, x1 = max(v - 24, 0), min(v + 25, h), max(u - 24, 0), min(u + 25, w)
    x = np.asarray(rgb[y0:y1, x0:x1], dtype=np.float64)
    vv, uu = np.mgrid[y0:y1, x0:x1]
    r2 = (uu - u) ** 2 + (vv - v) ** 2
    c = x[..., :2] / (x.sum(axis=2, keepdims=True) + 1e-6)
    disc, ring = r2 <= 36, (r2 >= 144) & (r2 <= 576)
    if disc.sum() < 5 or ring.sum() < 5:
        return float("inf")
    return float(100 * np.linalg.norm(c[disc].mean(axis=0) - c[ring].mean(axis=0)))


def _blur_window(g: np.ndarray, win: tuple, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur(g, (0, 0), sigma)`` (H, W) float32 read on ``win`` (y0, y1, x0, x1) only:
    blurred on the window grown by the kernel's radius (clipped to the image, whose border is
    then the frame's own), the same values as blurring the whole frame at a fraction of the cost."""
    import cv2

    r = int(round(sigma * 8 + 1)) // 2 + 1  # OpenCV's float kernel: ksize = round(8 sigma + 1) | 1
    y0, y1, x0, x1 = win
    w = g.shape[1]
    # columns in whole blocks of 32 from a multiple of 32: OpenCV's vector loops then split the
    # crop's columns as they split the frame's (a loop's scalar tail rounds differently)
    c0 = max(x0 - r, 0) // 32 * 32
    c1 = min(c0 + -(-(min(x1 + r, w) - c0) // 32) * 32, w)
    e = (max(y0 - r, 0), min(y1 + r, g.shape[0]), c0, c1)
    out = cv2.GaussianBlur(np.ascontiguousarray(g[e[0]:e[1], e[2]:e[3]]), (0, 0), sigma)
    return out[y0 - e[0]:y1 - e[0], x0 - e[2]:x1 - e[2]]


def consistency(rgb: np.ndarray, depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray,
                table_height: float = 0.0, config: ConsistencyConfig = _DEFAULT,
                grey: np.ndarray | None = None, heights: DepthHeights | None = None) -> Consistency | None:
    """Measure whether the image's nipple lies on the depth's dome (module docstring); None if no dome.

    Everything after the dome's mask is computed on its bounding box grown by the widest reach
    of a rule (the search margin, the table ring; :func:`_dome`), the same values as on the whole
    frame. ``grey``: the image's grey levels (H, W) float32 when the caller has them (:func:`_grey`);
    ``heights``: the frame's :class:`~deepmp_edge.planning.perception.DepthHeights` when the caller has them.
    """
    g = _grey(rgb) if grey is None else grey
    begun = _begin(depth, intr, extrinsics, table_height, config, g, heights)
    return None if begun is None else _finish(rgb, intr, config, g, begun)


def _begin(depth, intr, extrinsics, table_height, config, g, heights):
    """The dome's window (:func:`_dome_window`) and the image's wide blur on it begun on a thread
    of its own (sigma 15: about 40 % of the check; OpenCV releases the GIL, so on a two-core robot
    PC the rest of the check runs beside it), or None without a dome."""
    margin = max(int(config.search_margin), 20, int(config.rim_band)) + 2
    dome = _dome_window(depth, intr, extrinsics, table_height, config.apex_band, margin, heights)
    return None if dome is None else (dome, Background(_blur_window, g, dome[-1], config.blob_sigmas[1]))


def _finish(rgb, intr, config, g, begun) -> Consistency:
    """:func:`consistency`'s measurement from :func:`_begin`'s dome and wide blur (waited for here)."""
    (mask, apex, rng, above, win), wide = begun
    y0, y1, x0, x1 = win
    s0 = config.blob_sigmas[0]
    try:
        narrow = _blur_window(g, win, s0)
        # search the image where the depth has its dome (the gripper fingers and distractors
        # elsewhere in the frame are dark too; so is the dome's shaded rim: a band along the
        # outline is left out), never at the border
        outside, inside = _outline_distances(mask)
        window = outside <= config.search_margin
        if config.rim_band > 0:
            window &= (outside > config.rim_band) | (inside > config.rim_band)
        b = min(config.border, g.shape[0] // 4, g.shape[1] // 4)
        rows, cols = np.arange(y0, y1), np.arange(x0, x1)
        window &= ((rows >= b) & (rows < g.shape[0] - b))[:, None] & ((cols >= b) & (cols < g.shape[1] - b))[None, :]
        window &= ~above
        crop = np.asarray(rgb)[y0:y1, x0:x1]
        body = _body_contrast(crop, outside, inside)
        mean = masked_mean_var(channel_planes(np.asarray(crop, dtype=np.float64)), mask, var=False)[0]  # crop[mask].mean(axis=0)
    finally:
        wide.wait()
    dog = narrow - wide.result()
    masked = np.where(window, dog, np.inf)
    k = int(np.argmin(masked))
    v, u = np.unravel_index(k, masked.shape)
    v, u = int(v) + y0, int(u) + x0
    strength = float(-masked.flat[k]) if np.isfinite(masked.flat[k]) else 0.0
    nipple = np.array([u, v], dtype=float) if strength >= config.min_blob_contrast else None
    cand = (float(np.linalg.norm(np.array([u, v], dtype=float) - apex) * rng / np.sqrt(intr.fx * intr.fy))
            if np.isfinite(masked.flat[k]) else None)
    offset = cand if nipple is not None else None
    chroma = _chroma_contrast(rgb, u, v) if nipple is not None else float("inf")
    return Consistency(nipple, apex, offset, strength, body, float(mean[0] / max(mean[2], 1.0)), cand, chroma)


def check_frame_consistency(rgb: np.ndarray, depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray,
                            table_height: float = 0.0, config: ConsistencyConfig = _DEFAULT,
                            heights: DepthHeights | None = None) -> Consistency | None:
    """Raise :class:`InconsistentFrame` for a texture-free image, an image/depth mismatch or swapped channels
    (``heights``: the frame's :class:`~deepmp_edge.planning.perception.DepthHeights`, computed here without).

    Returns the measurement (None when the depth shows no dome: the phantom check refuses that).
    """
    g = _grey(rgb)
    begun, failed = None, None
    try:  # the dome and its wide blur first, so the texture statistics run beside the blur ...
        begun = _begin(depth, intr, extrinsics, table_height, config, g, heights)
    except Exception as exc:  # ... but a texture-free image is refused first, as it always was
        failed = exc
    try:
        tex = texture_stats(rgb, config, g)
        if tex.texture_free(config):
            raise InconsistentFrame(
                f"the image is uniform or texture-free (grey std {tex.grey_std:.1f} < {config.min_grey_std} or "
                f"{100 * tex.texture_fraction:.1f}% textured pixels < {100 * config.min_texture_fraction:.0f}%)")
        if failed is not None:
            raise failed
        c = None if begun is None else _finish(rgb, intr, config, g, begun)
    finally:
        if begun is not None:
            begun[1].wait()
    if c is None:
        return c
    if c.consistent(config):
        if c.red_blue < config.min_red_blue:  # the right scene, the wrong channel order
            raise InconsistentFrame(
                f"the phantom looks blue (red/blue {c.red_blue:.2f} < {config.min_red_blue}): a bgr8 frame passed as "
                "rgb8 (--encoding bgr8, or encoding='bgr8' in the API), or not the depth's scene")
        return c
    if c.nipple_pixel is not None and not c.shading(config):
        raise InconsistentFrame(
            f"image and depth disagree: the nipple seen in the image is {1000 * c.offset:.0f} mm from the top of "
            f"the dome in the depth (at most {1000 * config.max_nipple_offset:.0f} mm)")
    raise InconsistentFrame(
        f"image and depth disagree: the image shows no phantom where the depth has its dome (colour contrast "
        f"{c.body_contrast:.2f} < {config.min_body_contrast})")
