"""The skin around the nipple at the depth's full resolution (the scene's raster cuts its bump).

The collision scene's skin is a raster of every sixth depth pixel (about 5 mm at the phantom),
triangulated: it cuts the top of the nipple's bump (about 5 mm high and 9 mm across) by up to
3 mm. The reach already takes the nipple's height from the raw depth points
(:func:`deepmp_edge.planning.perception.detect_nipple`); a wedge that followed the raster over
the first centimetre would press that much deeper into the true skin than planned (measured on
development scenes: 6-8 mm instead of 3 mm within 5 mm of the nipple). :class:`Relief` is the
height of the skin around the nipple from the depth itself: the base-frame height of every pixel
of a window around the nipple, averaged over ``window`` x ``window`` pixels (the sensor's
0.9 mm noise at 0.55 m becomes about 0.2 mm, and a 4.5 mm average cuts a 4.5 mm-sigma bump's
top by about 0.2 mm). :meth:`Relief.blend` puts it in place of the scene's height within
``inner`` of the nipple and fades back to the scene by ``outer``.

Pure functions of the frame; nothing here changes the scene the safety stage checks against.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from deepmp_edge.core.camera import Intrinsics, pixel_rays
from deepmp_edge.core.validate import as_array
from deepmp_edge.safety.skin import window_sample

__all__ = ["Relief", "nipple_relief"]


@dataclass(frozen=True)
class Relief:
    """Smoothed base-frame skin height in a pixel window around the nipple.

    Attributes
    ----------
    height : array (h, w), metres in the base frame, NaN where the depth had no valid pixel
    box : (y0, x0), the window's top-left pixel in the frame
    intrinsics : Intrinsics
    extrinsics : array (4, 4), the (corrected) camera pose in the base frame
    centre : array (2,), the nipple's base-frame x, y
    inner, outer : float, metres: the relief replaces the scene within ``inner`` of ``centre``
        and fades back to it, linearly, by ``outer``
    """

    height: np.ndarray
    box: tuple[int, int]
    intrinsics: Intrinsics
    extrinsics: np.ndarray
    centre: np.ndarray
    inner: float
    outer: float

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Relief height under ``points`` (P, 3) (their x, y; their z only places the ray), (P,);
        NaN outside the window or over invalid depth."""
        return window_sample(self.height, self.box, self.intrinsics, np.linalg.inv(self.extrinsics), points)

    def blend(self, xy: np.ndarray, scene_height: np.ndarray) -> np.ndarray:
        """Skin height at ``xy`` (P, 2): the relief near the nipple, the scene's ``scene_height``
        (P,) elsewhere and wherever the relief has no data, (P,)."""
        xy = as_array("xy", xy, shape=(None, 2))
        zs = as_array("scene_height", scene_height, shape=(len(xy),))
        r = np.linalg.norm(xy - self.centre, axis=1)
        wgt = np.clip((self.outer - r) / (self.outer - self.inner), 0.0, 1.0)
        zr = self.sample(np.column_stack([xy, zs]))
        ok = np.isfinite(zr) & (wgt > 0)
        out = zs.copy()
        out[ok] = wgt[ok] * zr[ok] + (1 - wgt[ok]) * zs[ok]
        return out


def nipple_relief(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, nipple_pixel: np.ndarray,
                  nipple_xy: np.ndarray, half_px: int = 24, window: int = 5,
                  inner: float = 0.008, outer: float = 0.012) -> Relief:
    """The :class:`Relief` of the ``2 half_px + 1`` pixel window centred on ``nipple_pixel``
    (u, v) of ``depth`` (H, W) metres, seen through ``extrinsics`` (4, 4).

    ``half_px`` = 24 is 20 mm at 0.55 m, beyond ``outer``; ``window`` pixels are averaged (only
    valid ones; a pixel with fewer than half its window valid is NaN)."""
    depth = as_array("depth", depth, shape=(intr.height, intr.width))
    u, v = (int(round(float(c))) for c in as_array("nipple_pixel", nipple_pixel, shape=(2,)))
    y0, y1 = max(0, v - half_px), min(intr.height, v + half_px + 1)
    x0, x1 = max(0, u - half_px), min(intr.width, u + half_px + 1)
    d = np.asarray(depth, dtype=np.float64)[y0:y1, x0:x1]
    rx, ry = pixel_rays(np.arange(x0, x1), np.arange(y0, y1), intr)
    r = np.asarray(extrinsics, dtype=float)[2]
    valid = d > 0
    z = np.where(valid, (r[0] * rx[None, :] + r[1] * ry[:, None] + r[2]) * d + r[3], 0.0)
    k = (window, window)
    total = cv2.boxFilter(z, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(valid.astype(np.float64), -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    height = np.where(count >= 0.5 * window * window, total / np.maximum(count, 1.0), np.nan)
    return Relief(height=height, box=(y0, x0), intrinsics=intr, extrinsics=np.asarray(extrinsics, dtype=float),
                  centre=as_array("nipple_xy", nipple_xy, shape=(2,)).copy(), inner=inner, outer=outer)
