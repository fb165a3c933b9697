"""Classical perception of the phantom: nipple from depth and colour, WPP target disk, yaw, shape.

No learning: the geometry comes from the depth image through the shared camera model, the
nipple is refined as the darkest blob near the top of the dome. Used by the planner (wedge-path
targets relative to the detected nipple) and by the classical baseline of the benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.camera import Intrinsics, pixel_rays, project, transform_points
from deepmp_edge.core.preprocess import TARGET_COLOUR
from deepmp_edge.core.raster import largest_region, median_above, median_window
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.order_stats import median, percentile
from deepmp_edge.planning.config import PlanningConfig

__all__ = [
    "Detection",
    "DetectionError",
    "height_map",
    "detect_nipple",
    "detect_target_disk",
    "estimate_yaw",
    "PhantomShape",
    "check_phantom",
    "DepthHeights",
    "depth_heights",
]

#: Points higher than this above the table belong to an object on it, metres.
OBJECT_HEIGHT = 0.008
#: The yaw is read from the outline of the dome above this height (its lower flanks are partly
#: hidden from the camera, which skews the outline), metres.
YAW_HEIGHT = 0.02


class DetectionError(Refusal):
    """No phantom (or no target disk) could be found in the image."""


@dataclass(frozen=True)
class Detection:
    """A detected point: pixel (u, v) in the input image and position in the base frame."""

    pixel: np.ndarray
    position: np.ndarray


def base_grid(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, stride: int = 1) -> np.ndarray:
    """Base-frame position of every ``stride``-th pixel, shape (H / stride, W / stride, 3).

    NaN where the depth is invalid. Computed on the pixel grid directly (no point list), which
    keeps a full 640x480 frame to a few milliseconds.
    """
    d = np.asarray(depth, dtype=np.float64)[::stride, ::stride]
    v, u = np.mgrid[0 : intr.height : stride, 0 : intr.width : stride]
    z = np.where(d > 0, d, np.nan)
    x, y = pixel_rays(u, v, intr)
    cam = np.stack([x * z, y * z, z], axis=-1)  # [h, w, 3]
    t = np.asarray(extrinsics, dtype=float)
    return cam @ t[:3, :3].T + t[:3, 3]


def height_map(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0,
               stride: int = 1) -> np.ndarray:
    """Height above the table of every ``stride``-th pixel, shape (H / stride, W / stride); NaN
    where depth is invalid.

    The third row of :func:`base_grid` alone (the height needs no x, y), with the pixel rays as
    one row and one column broadcast over the grid (the same numbers as a full pixel grid)."""
    d = np.asarray(depth)[::stride, ::stride]
    x, y = pixel_rays(np.arange(0, intr.width, stride), np.arange(0, intr.height, stride), intr)
    r = np.asarray(extrinsics, dtype=float)[2]
    # in place on one (H, W) float64 array: the same operations in the same order as
    # (r0 x + r1 y + r2) * where(d > 0, d, nan) + (r3 - table) (a float32 depth is widened exactly)
    h = r[0] * x[None, :] + r[1] * y[:, None]
    h += r[2]
    h *= d
    h[~(d > 0)] = np.nan
    h += r[3] - table_height
    return h


def _box_points(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, box: tuple) -> np.ndarray:
    """Base-frame position of every pixel of ``box`` (y0, y1, x0, x1), shape (y1 - y0, x1 - x0, 3),
    NaN where the depth is invalid: each coordinate as :func:`height_map` computes the height."""
    y0, y1, x0, x1 = box
    d = np.asarray(depth, dtype=np.float64)[y0:y1, x0:x1]
    x, y = pixel_rays(np.arange(x0, x1), np.arange(y0, y1), intr)
    z = np.where(d > 0, d, np.nan)
    t = np.asarray(extrinsics, dtype=float)
    return np.stack([(r[0] * x[None, :] + r[1] * y[:, None] + r[2]) * z + r[3] for r in t[:3]], axis=-1)


def _mask_points(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, box: tuple, mask: np.ndarray,
                 coords: int = 3) -> list[np.ndarray]:
    """The first ``coords`` base-frame coordinates (each (N,)) of the pixels of ``mask`` (a bool
    array over ``box``), in row-major order: ``_box_points(depth, intr, extrinsics, box)[mask]``'s
    columns, computed the same way on the N pixels only."""
    y0, y1, x0, x1 = box
    vv, uu = np.nonzero(mask)
    d = np.asarray(depth)[y0:y1, x0:x1][vv, uu].astype(np.float64)
    x, y = pixel_rays(np.arange(x0, x1), np.arange(y0, y1), intr)
    xs, ys = x[uu], y[vv]
    z = np.where(d > 0, d, np.nan)
    t = np.asarray(extrinsics, dtype=float)
    return [(r[0] * xs + r[1] * ys + r[2]) * z + r[3] for r in t[:coords]]


@dataclass(frozen=True, eq=False)
class DepthHeights:
    """A frame's heights above the table, computed once and shared by the checks of one frame
    (:func:`depth_heights`; :func:`check_phantom`, :func:`detect_nipple`, :func:`estimate_yaw`
    and :func:`deepmp_edge.planning.consistency.check_frame_consistency` take it as ``heights``,
    and compute the same themselves without it).

    Attributes
    ----------
    heights : array (H, W) float64, :func:`height_map` (NaN where the depth is invalid)
    filled : array (H, W) float32, the heights with NaN as 0 (what the median filters read)
    dome : (mask, box) or None, :func:`deepmp_edge.core.raster.largest_region` of the 5 x 5
        median-filtered heights above :data:`OBJECT_HEIGHT` (the largest raised object)
    table_height : float, m
    """

    heights: np.ndarray
    filled: np.ndarray
    dome: tuple | None
    table_height: float

    def check(self, depth: np.ndarray, table_height: float) -> "DepthHeights":
        """Itself, or ValueError when it was not computed for a frame of this shape and table."""
        if self.heights.shape != np.shape(depth) or float(table_height) != self.table_height:
            raise ValueError(f"heights: computed for a {self.heights.shape} frame at table height {self.table_height}, "
                             f"given {np.shape(depth)} at {table_height}")
        return self


def depth_heights(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0) -> DepthHeights:
    """The frame's :class:`DepthHeights` (depth (H, W) metres, 0 invalid; extrinsics (4, 4))."""
    h = height_map(depth, intr, extrinsics, table_height)
    filled = h.astype(np.float32)  # nan_to_num(h, nan=0).astype(float32): +-inf become +-inf either way
    filled[np.isnan(h)] = 0.0
    return DepthHeights(h, filled, largest_region(median_above(filled, OBJECT_HEIGHT, 5)), float(table_height))


def _heights(depth, intr, extrinsics, table_height, heights: DepthHeights | None) -> DepthHeights:
    return depth_heights(depth, intr, extrinsics, table_height) if heights is None else heights.check(depth, table_height)


@dataclass(frozen=True)
class PhantomShape:
    """Measured shape of the largest object on the table."""

    height: float
    diameter: float
    profile_ratio: float


def check_phantom(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0,
                  config: PlanningConfig = PlanningConfig(), heights: DepthHeights | None = None) -> PhantomShape:
    """Refuse a frame whose largest object on the table is not dome-shaped like a phantom.

    The autoencoder's reconstruction error flags images unlike the training images, but a bare
    table or a box is easy to reconstruct; this geometric check catches those from the depth:
    the object must be ``config.phantom_min_height``-``phantom_max_height`` high,
    ``phantom_min_diameter``-``phantom_max_diameter`` across (equivalent circle of its footprint)
    and rounded (profile ratio at most ``phantom_max_profile_ratio``).

    Raises
    ------
    DetectionError
        With a one-line reason naming the measured value.
    """
    if heights is None:
        h = height_map(depth, intr, extrinsics, table_height, stride=2)  # [240, 320]
        h32 = np.nan_to_num(h, nan=0.0).astype(np.float32)
    else:  # every second pixel of the full heights: the same numbers
        heights.check(depth, table_height)
        h, h32 = heights.heights[::2, ::2], heights.filled[::2, ::2]
    region = largest_region(median_above(h32, OBJECT_HEIGHT, 3))
    if region is None:
        raise DetectionError("no phantom in view: nothing stands on the table")
    obj_box, (y0, y1, x0, x1) = region
    hb = h[y0:y1, x0:x1]
    obj = obj_box & np.isfinite(hb)
    z = hb[obj]
    if len(z) < 50:
        raise DetectionError("no phantom in view: the object on the table is too small")
    top = float(percentile(z, 99.5))
    # footprint: each pixel of the (straight-down) view covers (stride * depth / f)^2 of the table
    d = np.asarray(depth, dtype=np.float64)[::2, ::2][y0:y1, x0:x1]
    area = float(np.sum((2 * d[obj] / intr.fx) * (2 * d[obj] / intr.fy)))
    diameter = float(2 * np.sqrt(area / np.pi))
    ratio = float(np.mean(z > 0.5 * top) / max(np.mean(z > 0.1 * top), 1e-9))
    shape = PhantomShape(height=top, diameter=diameter, profile_ratio=ratio)
    lo, hi = config.phantom_min_height, config.phantom_max_height
    if not lo <= top <= hi:
        raise DetectionError(f"no phantom in view: the object on the table is {1000 * top:.0f} mm high "
                             f"(a phantom is {1000 * lo:.0f}-{1000 * hi:.0f} mm)")
    lo, hi = config.phantom_min_diameter, config.phantom_max_diameter
    if not lo <= diameter <= hi:
        raise DetectionError(f"no phantom in view: the object on the table is {1000 * diameter:.0f} mm across "
                             f"(a phantom is {1000 * lo:.0f}-{1000 * hi:.0f} mm)")
    if ratio > config.phantom_max_profile_ratio:
        raise DetectionError(f"no phantom in view: the object on the table has a flat top (profile ratio "
                             f"{ratio:.2f} > {config.phantom_max_profile_ratio}), not a dome")
    return shape


def detect_nipple(
    rgb: np.ndarray, depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0,
    band: float = 0.001, radius: float = 0.002, heights: DepthHeights | None = None,
) -> Detection:
    """Find the nipple: the apex of the largest raised object (the nipple's bump on the dome's top).

    The phantom lies on its back, so its nipple is its highest point; the depth gives that to
    about a millimetre, where the areola's colour does not: shading and the light's direction
    pull the darkest pixels 4-6 mm (p50) towards the shadowed side, and one phantom in ten (the
    training domain's one-colour silicone) has no areola. Position: the median base-frame x, y of
    the object's points within ``band`` of its (median-filtered) top, its height the median of
    the raw points within ``radius`` of that (the scene's triangulated raster cuts the bump's top
    by 1-2 mm).

    The assumption is the set-up's (a phantom on its back, nipple on top, as in the paper and
    every simulated domain); a phantom whose nipple sits off its apex would be targeted at the
    apex. The image cannot cross-check it usefully: on 30 training-domain frames the darkest
    upper-dome pixels lay 2-14 mm from the apex with an areola and up to 20 mm without one
    (shading). ``rgb`` is validated by the caller and unused here.

    Parameters
    ----------
    rgb : array, shape (H, W, 3), uint8
    depth : array, shape (H, W), metres, 0 = invalid

    Raises
    ------
    DetectionError
        When nothing higher than :data:`OBJECT_HEIGHT` stands on the table, or it is lower than 20 mm.
    """
    geo = _heights(depth, intr, extrinsics, table_height, heights)
    h, h32, region = geo.heights, geo.filled, geo.dome
    if region is None:
        raise DetectionError("no object stands on the table")
    obj, box = region
    y0, y1, x0, x1 = box
    h_filled = median_window(h32, 5, box)  # the median-filtered heights over the object's box
    top = float(np.max(h_filled[obj]))
    if top < 0.02:
        raise DetectionError(f"the largest object is only {1000 * top:.0f} mm high: not a phantom")
    hb = h[y0:y1, x0:x1]
    # the apex: raw points of the object within ``band`` of the filtered top (a lone flying pixel
    # above it does not survive the median filter that sets the top)
    near = obj & np.isfinite(hb) & (hb >= top - band) & (hb <= top + band)
    if not np.any(near):
        near = obj & (h_filled >= top - band)
    # base-frame points of the masked pixels only: the numbers of _box_points(...)[mask]
    xy = median(np.column_stack(_mask_points(depth, intr, extrinsics, box, near, 2)), axis=0)
    pts = np.column_stack(_mask_points(depth, intr, extrinsics, box, obj & np.isfinite(hb), 3))
    close = np.linalg.norm(pts[:, :2] - xy, axis=1) <= radius
    if not np.any(close):
        raise DetectionError("no valid depth at the detected nipple")
    pos = np.array([xy[0], xy[1], float(median(pts[close, 2]))])
    pix = project(transform_points(np.linalg.inv(extrinsics), pos[None]), intr)[0]
    return Detection(pixel=pix, position=pos)


def estimate_yaw(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0,
                 heights: DepthHeights | None = None) -> float:
    """Direction of the phantom footprint's major axis in the base frame, rad in (-pi/2, pi/2].

    The dome is slightly elliptical, its major axis along the phantom's x axis; the outline of
    its points higher than :data:`YAW_HEIGHT` gives that axis up to a half turn, resolved to the
    branch nearest the robot's +x axis.
    """
    d = np.asarray(depth, dtype=np.float64)[::2, ::2]
    x, y = pixel_rays(np.arange(0, intr.width, 2), np.arange(0, intr.height, 2), intr)
    x, y = np.broadcast_to(x[None, :], d.shape), np.broadcast_to(y[:, None], d.shape)
    t = np.asarray(extrinsics, dtype=float)
    h = (height_map(depth, intr, extrinsics, table_height, stride=2) if heights is None
         else heights.check(depth, table_height).heights[::2, ::2])
    high = h > YAW_HEIGHT  # False where invalid
    xs, ys, zs = x[high], y[high], d[high]
    xy = np.column_stack([(r[0] * xs + r[1] * ys + r[2]) * zs + r[3] for r in t[:2]])
    if len(xy) < 50:
        raise DetectionError("no object stands on the table")
    vals, vecs = np.linalg.eigh(np.cov(xy, rowvar=False))
    major = vecs[:, np.argmax(vals)]
    yaw = float(np.arctan2(major[1], major[0]))
    if yaw <= -np.pi / 2:
        yaw += np.pi
    elif yaw > np.pi / 2:
        yaw -= np.pi
    return yaw


def detect_target_disk(image256: np.ndarray, tol: int = 40) -> np.ndarray:
    """Pixel (u, v) of the brown WPP target disk in a 256x256 RGB image.

    Raises
    ------
    DetectionError
        When no pixel is within ``tol`` of the disk's colour.
    """
    img = np.asarray(image256).astype(int)
    dist = np.abs(img - np.array(TARGET_COLOUR)).sum(axis=2)
    v, u = np.nonzero(dist < tol)
    if len(u) < 5:
        raise DetectionError("no target disk in the image")
    # keep the cluster around the strongest response (robust to a few stray skin pixels)
    best = np.argmin(dist[v, u])
    keep = (np.abs(u - u[best]) < 12) & (np.abs(v - v[best]) < 12)
    return np.array([u[keep].mean(), v[keep].mean()])
