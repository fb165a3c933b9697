"""The D435i's depth as the renderer records it, from the noise-free depth of a frame.

Noise whose standard deviation grows with z^2 (:data:`DEPTH_NOISE`), a smooth low-frequency
wobble, 1 mm quantisation (:data:`DEPTH_UNIT`), the minimum range, and holes: at depth
discontinuities (or flying pixels mixing both sides), in the stereo occlusion band beside
foreground edges, on grazing and dark surfaces, random speckle and blobs; a depth bias on the
silicone. :class:`~deepmp_edge.sim.render.RenderStyle` switches generator 2.0's artefacts on.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.sim.textures import value_noise

__all__ = ["DEPTH_NOISE", "DEPTH_UNIT", "MIN_RANGE", "sensor_depth"]

#: Depth noise standard deviation = DEPTH_NOISE * z^2 (metres; 0.9 mm at 0.55 m).
DEPTH_NOISE = 0.003
#: Depth quantisation step (the D435i's default depth unit), metres.
DEPTH_UNIT = 0.001
#: The D435i's minimum range, metres: nothing closer has depth.
MIN_RANGE = 0.11


def sensor_depth(clean: np.ndarray, hit: np.ndarray, on_phantom: np.ndarray, normal: np.ndarray, view: np.ndarray,
                 lum: np.ndarray, obj: np.ndarray, rng: np.random.Generator, st, intr: Intrinsics
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Depth and validity of one frame before any mask of the caller's (the gripper).

    Parameters
    ----------
    clean : array, shape (H, W), noise-free optical-axis depth, 0 where nothing is hit
    hit : array of bool, shape (H * W,), rays that hit anything
    on_phantom : array of bool, shape (H, W), pixels showing the phantom's dome
    normal, view : arrays, shape (H * W, 3), surface normal and unit direction to the camera
    lum : array, shape (H, W), the pixel's brightness (albedo times shading)
    obj : array of int, flat indices of the pixels showing anything but the table
    rng : the frame's generator (drawn from in a fixed order)
    st : RenderStyle

    Returns
    -------
    depth : float32 (H, W), metres; valid : bool (H, W)
    """
    import cv2

    h, w = clean.shape
    z = clean.astype(np.float32)
    wobble = np.float32(0.3e-3) * value_noise(rng, (h, w), (6, 8))
    depth = z + np.float32(DEPTH_NOISE) * z * z * rng.standard_normal((h, w), dtype=np.float32) + wobble
    if st.silicone_bias:
        depth = np.where(on_phantom, depth + np.float32(st.silicone_bias), depth)
    depth = np.rint(depth / np.float32(DEPTH_UNIT)) * np.float32(DEPTH_UNIT)
    valid = hit.reshape(h, w) & (z > MIN_RANGE)
    gy, gx = np.gradient(z)
    jump = (np.abs(gx) + np.abs(gy)) > 0.005
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    r1 = rng.random((h, w), dtype=np.float32)
    r2 = rng.random((h, w), dtype=np.float32)
    if st.flying_pixels > 0:  # edge pixels mixing the near and far side instead of a hole
        near = cv2.erode(z, np.ones((3, 3), np.uint8))
        far = cv2.dilate(z, np.ones((3, 3), np.uint8))
        mix = rng.random((h, w), dtype=np.float32)
        flying = jump & (r1 < 0.8) & (r2 < np.float32(st.flying_pixels))
        depth = np.where(flying, near + (far - near) * mix, depth)
        valid &= ~(jump & (r1 < 0.8) & ~flying)
    else:
        valid &= ~(jump & (r1 < 0.8))
    if st.shadow_band:  # background left of a foreground edge, unseen by the second imager
        disp = np.where(z > 0, np.float32(intr.fx * st.baseline) / np.maximum(z, 1e-3), 0).astype(np.float32)
        occl = np.zeros((h, w), bool)
        k_max = int(min(48, np.ceil(float(disp.max() - disp[disp > 0].min())) if (disp > 0).any() else 0))
        for k in range(1, k_max + 1):
            occl[:, :-k] |= (disp[:, k:] - disp[:, :-k]) > k
        valid &= ~occl
    if len(obj):
        grazing = np.ones(h * w, dtype=np.float32)
        grazing[obj] = np.einsum("pi,pi->p", normal[obj], view[obj])
        valid &= ~((grazing.reshape(h, w) < 0.35) & (r2 < 0.7))
    valid &= ~((lum < 0.06) & (r1 > 0.4))
    valid &= r2 > rng.uniform(0.002, 0.008) * st.hole_scale
    blobs = value_noise(rng, (h, w), (24, 32))
    valid &= blobs < rng.uniform(2.3, 2.9) / max(st.hole_scale, 1e-6) ** 0.25
    return depth, valid
