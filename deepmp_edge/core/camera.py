"""Pinhole model of the wrist RealSense D435i colour stream: projection and back-projection.

Pure numpy. Camera coordinates are the optical frame (z forward, x right, y down); pixels are
(u, v) with u along the image width. Depth images are float32 metres with 0 for invalid pixels.
The camera pose at the home configuration comes from :mod:`deepmp_edge.core.robot`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from deepmp_edge.core.robot import CAMERA_FRAME, HOME, frame_pose
from deepmp_edge.core.validate import as_array

__all__ = [
    "Intrinsics",
    "D435I",
    "project",
    "pixel_rays",
    "backproject",
    "depth_to_points",
    "transform_points",
    "camera_extrinsics",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        """K, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another resolution (a resized image)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(**{k: d[k] for k in ("fx", "fy", "cx", "cy", "width", "height")})


#: D435i colour stream at 640x480 (typical factory calibration, 69 x 42 degree field of view).
D435I = Intrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixel coordinates of camera-frame points.

    Parameters
    ----------
    points : array, shape (P, 3), camera frame, metres, z > 0

    Returns
    -------
    uv : array, shape (P, 2); NaN for points at or behind the camera plane
    """
    p = as_array("points", points, shape=(None, 3))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy])
    uv[z <= 0] = np.nan
    return uv


def pixel_rays(u: np.ndarray, v: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates ``((u - cx) / fx, (v - cy) / fy)`` of pixels (the one inverse pinhole).

    ``u`` and ``v`` are arrays of any one shape (a pixel list, a grid); a camera-frame point at
    depth ``z`` along the optical axis is ``(x z, y z, z)``.
    """
    return (np.asarray(u, dtype=float) - intr.cx) / intr.fx, (np.asarray(v, dtype=float) - intr.cy) / intr.fy


def backproject(uv: np.ndarray, depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points of pixels with known depth.

    Parameters
    ----------
    uv : array, shape (P, 2), pixels
    depth : array, shape (P,), metres along the optical axis

    Returns
    -------
    points : array, shape (P, 3)
    """
    uv = as_array("uv", uv, shape=(None, 2))
    z = as_array("depth", depth, shape=(len(uv),))
    x, y = pixel_rays(uv[:, 0], uv[:, 1], intr)
    return np.column_stack([x * z, y * z, z])


def depth_to_points(depth: np.ndarray, intr: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image (0 = invalid) into a camera-frame point cloud.

    Parameters
    ----------
    depth : array, shape (H, W), metres
    stride : int
        Keep every ``stride``-th row and column.

    Returns
    -------
    points : array, shape (P, 3), valid pixels only
    pixels : array, shape (P, 2) of int, (u, v) of each point
    """
    dep = np.asarray(depth)
    d = as_array("depth", dep, shape=(intr.height, intr.width), dtype=np.float32 if dep.dtype == np.float32 else np.float64)
    v, u = np.mgrid[0 : intr.height : stride, 0 : intr.width : stride]
    z = d[::stride, ::stride].astype(np.float64)  # only the kept pixels in float64 (the same values)
    ok = z > 0
    uv = np.column_stack([u[ok], v[ok]])
    return backproject(uv.astype(float), z[ok], intr), uv


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a homogeneous transform (4, 4) to points (P, 3)."""
    t = as_array("transform", transform, shape=(4, 4))
    p = as_array("points", points, shape=(None, 3))
    # einsum, not p @ R.T: BLAS's skinny (P, 3) x (3, 3) product is ~10x slower on 2 cores
    return np.einsum("ij,pj->pi", t[:3, :3], p) + t[:3, 3]


def camera_extrinsics(q: np.ndarray | None = None) -> np.ndarray:
    """base <- camera optical frame at configuration ``q`` (default: home), shape (4, 4)."""
    return frame_pose(HOME if q is None else q, CAMERA_FRAME)
