"""The skin a contact task is judged on: the scene, except where it fills the depth's holes too high.

:func:`deepmp_edge.safety.scene_from_depth` fills the depth's holes with the nearest surface
towards the camera (:func:`deepmp_edge.core.raster.fill_holes`): right for the collision checks,
and no hole through the phantom. On the dome's steep outer flank, seen at a grazing angle and
full of holes, that reads the skin too high. Against the simulator's true phantom on 15
training-domain development frames (points more than 15 mm up the dome), the scene minus the
true skin is p50 -1.3 / p95 +0.6 mm where at least 95 % of the depth pixels within 2.5 mm are
valid (the silicone's depth bias), but p50 +2.0 / p95 +3.8 mm where fewer than 60 % are. A wedge
planned and checked on it ends in the air above the true skin (true contact on 70 % of one
development wedge's length, while the scene-based task check passed it).

:func:`hole_skin` fits a plane, by least squares, to the valid pixels around every pixel near a
hole (base-frame heights, 11 x 11 pixels): on the same points p50 +1.05 / p95 +3.2 mm (the
pixels beside a hole read high too: no local fit recovers the rest; a 31-pixel quadratic fit
gave p95 +2.8 mm at ten times the cost). :class:`ContactSkin` takes that plane wherever the
scene reads more than :data:`HOLE_TOLERANCE` higher near a hole. The collision checks keep the
scene; the planner's wedge contacts and the task checks (the planner's and the plan-file
gate's, both from the same depth) use the contact skin. Pure functions of the depth; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from deepmp_edge.core.camera import Intrinsics, pixel_rays, project, transform_points
from deepmp_edge.core.validate import as_array
from deepmp_edge.safety.scene import RASTER_RES, Scene, level_camera

__all__ = ["HoleSkin", "ContactSkin", "hole_skin", "contact_skin_from_depth", "window_sample", "HOLE_TOLERANCE",
           "HOLE_SHARE"]

#: The scene's skin is replaced where it reads more than this above the fitted plane (metres):
#: above the sensor's noise in a plane fitted to ~100 pixels (~0.1 mm) and the triangulated
#: scene's own deviation from the surface on the dome's well-measured parts (~1 mm at p95).
HOLE_TOLERANCE = 0.001

#: Pixels with fewer than this share of valid depth pixels in the 7 x 7 around them (about 5 mm
#: at the phantom) are near a hole: only there is the fitted plane used.
HOLE_SHARE = 0.8


@dataclass(frozen=True)
class HoleSkin:
    """Base-frame skin height fitted through the valid depth pixels of a window of the frame.

    Attributes
    ----------
    height : array (h, w), metres in the base frame; NaN with too few valid pixels around
    box : (y0, x0), the window's top-left pixel in the frame
    intrinsics : Intrinsics
    extrinsics : array (4, 4), the (corrected) camera pose in the base frame
    """

    height: np.ndarray
    box: tuple[int, int]
    intrinsics: Intrinsics
    extrinsics: np.ndarray

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Fitted height under ``points`` (P, 3) (their z only places the ray), (P,); NaN outside
        the window or where the fit had too few pixels (bilinear between pixels)."""
        inv = self.__dict__.get("_inverse")
        if inv is None:  # the camera-from-base transform, once
            inv = np.linalg.inv(self.extrinsics)
            object.__setattr__(self, "_inverse", inv)
        return window_sample(self.height, self.box, self.intrinsics, inv, points)


def window_sample(height: np.ndarray, box: tuple[int, int], intr: Intrinsics, camera_from_base: np.ndarray,
                  points: np.ndarray) -> np.ndarray:
    """A per-pixel field ``height`` (h, w) over the image window at ``box`` (y0, x0), read under
    base-frame ``points`` (P, 3) seen through ``camera_from_base`` (4, 4): bilinear between the
    pixels each point projects among, (P,); NaN outside the window or behind the camera."""
    p = as_array("points", points, shape=(None, 3))
    cam = transform_points(camera_from_base, p)
    uv = project(cam, intr) - np.array([box[1], box[0]], dtype=float)
    h, w = height.shape
    out = np.full(len(p), np.nan)
    with np.errstate(invalid="ignore"):
        u0, v0 = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        inside = (u0 >= 0) & (v0 >= 0) & (u0 < w - 1) & (v0 < h - 1) & (cam[:, 2] > 0)
    if not np.any(inside):
        return out
    i, j = v0[inside].astype(int), u0[inside].astype(int)
    fu, fv = uv[inside, 0] - j, uv[inside, 1] - i
    z = height
    out[inside] = ((1 - fv) * ((1 - fu) * z[i, j] + fu * z[i, j + 1])
                   + fv * ((1 - fu) * z[i + 1, j] + fu * z[i + 1, j + 1]))
    return out


def hole_skin(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, scene: Scene, window: int = 11,
              min_valid: int = 12, pad: int = 8, share_window: int = 7) -> HoleSkin | None:
    """The :class:`HoleSkin` of the image window that shows ``scene``'s phantom (its vertices
    projected through ``extrinsics`` (4, 4), grown by ``pad`` pixels), from ``depth`` (H, W)
    metres, 0 invalid; None without a phantom.

    The window is that of the phantom's bounding box (its eight corners projected). The height
    at each pixel is the plane fitted to the valid heights of the ``window`` x
    ``window`` pixels around it (11 pixels: 8-9 mm at the phantom's 0.45-0.55 m, wider than
    most of the flank's holes), NaN with fewer than ``min_valid`` of them; box filters give
    each window's moments at once. Only pixels near holes are fitted (fewer than
    :data:`HOLE_SHARE` of the ``share_window`` x ``share_window`` pixels around them valid); the
    rest are NaN, where the scene stands.
    """
    d_all = as_array("depth", depth, shape=(intr.height, intr.width), finite=False)
    if not scene.has_phantom:
        return None
    ext = as_array("extrinsics", extrinsics, shape=(4, 4))
    lo, hi = scene.phantom_bounds  # its box's eight corners bound its image
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = project(transform_points(np.linalg.inv(ext), corners), intr)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if len(uv) == 0:
        return None
    x0, y0 = (max(0, int(np.floor(c)) - pad) for c in uv.min(axis=0))
    x1 = min(intr.width, int(np.ceil(uv[:, 0].max())) + pad + 1)
    y1 = min(intr.height, int(np.ceil(uv[:, 1].max())) + pad + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    d = np.asarray(d_all, dtype=np.float64)[y0:y1, x0:x1]
    valid = np.isfinite(d) & (d > 0)
    w = valid.astype(np.float64)
    k = (window, window)

    def box_sum(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)

    share = cv2.boxFilter(w, -1, (share_window, share_window), borderType=cv2.BORDER_CONSTANT)
    s = box_sum(w)
    ok = (s >= min_valid) & (share < HOLE_SHARE)
    height = np.full(d.shape, np.nan)
    if not ok.any():
        return HoleSkin(height=height, box=(y0, x0), intrinsics=intr, extrinsics=ext.copy())
    rx, ry = pixel_rays(np.arange(x0, x1), np.arange(y0, y1), intr)
    r = ext[2]
    z = np.where(valid, (r[0] * rx[None, :] + r[1] * ry[:, None] + r[2]) * np.where(valid, d, 0.0) + r[3], 0.0)
    # pixel offsets from the window's centre: each window's moments about it (the fitted plane's
    # value at the centre is the intercept), by box filters of the products, read where fitted
    cols = np.arange(d.shape[1], dtype=np.float64)[None, :] - (x1 - x0) / 2
    rows = np.arange(d.shape[0], dtype=np.float64)[:, None] - (y1 - y0) / 2
    uu, vv = np.broadcast_to(cols, d.shape), np.broadcast_to(rows, d.shape)
    sums = [box_sum(a)[ok] for a in (w * uu, w * vv, w * uu * uu, w * vv * vv, w * uu * vv, z, z * uu, z * vv)]
    su, sv, suu, svv, suv, sz, szu, szv = sums
    u, v, n = uu[ok], vv[ok], s[ok]
    cu, cv_ = su - u * n, sv - v * n
    cuu = suu - 2 * u * su + u * u * n + 1e-6
    cvv = svv - 2 * v * sv + v * v * n + 1e-6
    cuv = suv - u * sv - v * su + u * v * n
    bu, bv = szu - u * sz, szv - v * sz
    # the 3 x 3 normal equations by Cramer's rule: the intercept only
    det = n * (cuu * cvv - cuv * cuv) - cu * (cu * cvv - cuv * cv_) + cv_ * (cu * cuv - cuu * cv_)
    num = sz * (cuu * cvv - cuv * cuv) - cu * (bu * cvv - cuv * bv) + cv_ * (bu * cuv - cuu * bv)
    height[ok] = num / det
    return HoleSkin(height=height, box=(y0, x0), intrinsics=intr, extrinsics=ext.copy())


@dataclass(frozen=True)
class ContactSkin:
    """The skin a contact is judged on: ``scene``'s, or ``holes``' plane where the scene reads
    more than :data:`HOLE_TOLERANCE` higher (module docstring). ``holes`` None: the scene's."""

    scene: Scene
    holes: HoleSkin | None

    def surface_height(self, xy: np.ndarray, scene_height: np.ndarray | None = None) -> np.ndarray:
        """Skin height above points, shape (P,) for xy (P, 2); ``scene_height`` (P,): the scene's
        there, when the caller has read it already."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        zs = self.scene.surface_height(xy) if scene_height is None else np.asarray(scene_height, dtype=float)
        if self.holes is None:
            return zs
        zf = self.holes.sample(np.column_stack([xy, zs]))
        low = np.isfinite(zf) & (zs - zf > HOLE_TOLERANCE)
        return np.where(low, zf, zs)

    def normal_depth(self, points: np.ndarray, step: float = 2 * RASTER_RES) -> np.ndarray:
        """Depth below this skin along its normal, shape (P,); > 0 inside: as
        :meth:`Scene.normal_depth` (vertical depth times the slope's cosine; the five heights
        per point looked up in one call)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        xy = p[:, :2]
        ex, ey = np.array([step, 0.0]), np.array([0.0, step])
        h = self.surface_height(np.concatenate([xy, xy + ex, xy - ex, xy + ey, xy - ey])).reshape(5, -1)
        gx = (h[1] - h[2]) / (2 * step)
        gy = (h[3] - h[4]) / (2 * step)
        return (h[0] - p[:, 2]) / np.sqrt(1.0 + gx**2 + gy**2)


def contact_skin_from_depth(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, scene: Scene) -> ContactSkin:
    """The :class:`ContactSkin` a checker rebuilds from a depth image (H, W) and the calibrated
    camera pose (4, 4), as the planner built it: the pose corrected against the table first
    (:func:`deepmp_edge.safety.scene.level_camera`, as :func:`scene_from_depth` does for
    ``scene``)."""
    cam = level_camera(depth, intr, extrinsics)
    return ContactSkin(scene, hole_skin(depth, intr, cam.extrinsics, scene))
