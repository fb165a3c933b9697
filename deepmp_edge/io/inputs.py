"""Validation of the planner's camera inputs: the RGB image and the depth image, checked once.

Rules (each failure raises :class:`~deepmp_edge.core.validate.InputError` with a one-line message
naming the file or argument):

- image: a readable 8-bit colour file (PNG, JPEG, ...) or an array, 3 channels (an alpha channel is
  dropped), exactly the resolution of the camera intrinsics in use (640x480 for the zoo's D435i;
  other cameras need their own intrinsics, since the models were trained on that view).
- depth: a ``.npy`` loaded with ``allow_pickle=False``, 2-D and the image's size, either float
  metres or uint16 millimetres (the RealSense raw format, converted with a 1 mm scale); finite;
  0 marks invalid pixels; valid pixels within ``DEPTH_RANGE`` metres; at least
  ``MIN_VALID_FRACTION`` of pixels valid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.files import load_image, load_npy

__all__ = ["DEPTH_RANGE", "MIN_VALID_FRACTION", "check_image", "check_depth", "read_image", "read_depth"]

#: Plausible depth of valid pixels, metres (the D435i's working range at the home pose).
DEPTH_RANGE = (0.1, 3.0)
#: Fewer valid depth pixels than this fraction means a blocked or broken sensor.
MIN_VALID_FRACTION = 0.3


def check_image(image: np.ndarray, intr: Intrinsics, name: str = "image") -> np.ndarray:
    """Validate an RGB image array; returns uint8 (H, W, 3) (alpha dropped)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise InputError(f"{name}: expected an 8-bit colour image, got dtype {img.dtype}")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(f"{name}: expected a 3-channel colour image (H, W, 3), got shape {img.shape}")
    if img.shape[:2] != (intr.height, intr.width):
        raise InputError(
            f"{name}: expected {intr.width}x{intr.height} (the camera's resolution), "
            f"got {img.shape[1]}x{img.shape[0]}"
        )
    return np.ascontiguousarray(img[:, :, :3])


def check_depth(depth: np.ndarray, intr: Intrinsics, name: str = "depth") -> np.ndarray:
    """Validate a depth array; returns float32 metres (H, W) with 0 for invalid pixels."""
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        d = d.astype(np.float32) / 1000.0
    elif d.dtype.kind == "f":
        d = d.astype(np.float32)
    else:
        raise InputError(f"{name}: expected float metres or uint16 millimetres, got dtype {d.dtype}")
    if d.shape != (intr.height, intr.width):
        raise InputError(f"{name}: expected shape ({intr.height}, {intr.width}) like the image, got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise InputError(f"{name}: contains {int(np.size(d) - np.isfinite(d).sum())} NaN or infinite value(s)")
    if np.any(d < 0):
        raise InputError(f"{name}: contains negative depth values")
    valid = d > 0
    if valid.mean() < MIN_VALID_FRACTION:
        raise InputError(f"{name}: only {100 * valid.mean():.0f}% of pixels are valid (need {100 * MIN_VALID_FRACTION:.0f}%)")
    lo, hi = DEPTH_RANGE
    vals = d[valid]
    if vals.min() < lo or vals.max() > hi:
        raise InputError(
            f"{name}: valid depth must lie in [{lo}, {hi}] m, got [{vals.min():.3f}, {vals.max():.3f}]"
            " (millimetres stored as float?)"
        )
    return d


def read_image(path: str | Path, intr: Intrinsics) -> np.ndarray:
    """Read and validate an RGB image file; errors name the file."""
    p = Path(path)
    return check_image(load_image(p), intr, name=str(p))


def read_depth(path: str | Path, intr: Intrinsics) -> np.ndarray:
    """Read (never unpickling) and validate a depth ``.npy``; errors name the file."""
    p = Path(path)
    return check_depth(load_npy(p, what="depth"), intr, name=str(p))
