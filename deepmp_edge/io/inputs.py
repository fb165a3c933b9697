"""Validation of the planner's camera inputs: the RGB image and the depth image, checked once.

Rules (each failure raises :class:`~deepmp_edge.core.validate.InputError` with a one-line message
naming the file or argument):

- image: an 8-bit colour PNG or JPEG file or an array, 3 channels (an alpha channel is dropped),
  exactly the resolution of the camera intrinsics in use (640x480 for the zoo's D435i; other
  cameras need their own intrinsics, since the models were trained on that view). A file's size
  and format are read from its header before any pixel is decoded. Arrays are RGB (ROS
  ``rgb8``) unless ``encoding="bgr8"`` (cv_bridge's default for RealSense colour) is given;
  files are decoded to true colours, ``encoding="bgr8"`` for a file whose channels were saved
  swapped.
- depth: a ``.npy`` whose header is read and bounded first (shape must be the image's), loaded
  with ``allow_pickle=False``; 2-D, either float metres or uint16 millimetres (the RealSense raw
  format, converted with a 1 mm scale). Invalid pixels follow ROS (REP 118): 0 in either format,
  and NaN / +-Inf in float depth; all become 0 (invalid) in the result. Valid pixels lie within
  ``DEPTH_RANGE`` metres; at least ``MIN_VALID_FRACTION`` of pixels are valid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.files import load_image, load_npy

__all__ = [
    "DEPTH_RANGE", "MIN_VALID_FRACTION", "ENCODINGS", "check_image", "check_depth", "read_image", "read_depth",
]

#: Plausible depth of valid pixels, metres (the D435i's working range at the home pose).
DEPTH_RANGE = (0.1, 3.0)
#: Fewer valid depth pixels than this fraction means a blocked or broken sensor.
MIN_VALID_FRACTION = 0.3
#: ROS ``sensor_msgs/Image`` colour encodings accepted.
ENCODINGS = ("rgb8", "bgr8")


def check_image(image: np.ndarray, intr: Intrinsics, name: str = "image", encoding: str = "rgb8") -> np.ndarray:
    """Validate a colour image array (H, W, 3|4) uint8; returns RGB uint8 (H, W, 3) (alpha dropped).

    ``encoding`` is the channel order of ``image``: 'rgb8' (default) or 'bgr8' (reordered to RGB).
    """
    if encoding not in ENCODINGS:
        raise InputError(f"encoding: expected one of {', '.join(ENCODINGS)}, got {encoding!r}")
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
    return np.ascontiguousarray(img[:, :, 2::-1] if encoding == "bgr8" else img[:, :, :3])


def check_depth(depth: np.ndarray, intr: Intrinsics, name: str = "depth") -> np.ndarray:
    """Validate a depth array (H, W); returns float32 metres (H, W) with 0 for invalid pixels.

    uint16 is millimetres (0 invalid); float is metres with 0, NaN and +-Inf invalid (REP 118).
    """
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        d = d.astype(np.float32) / 1000.0
    elif d.dtype.kind == "f":
        d = d.astype(np.float32)
    else:
        raise InputError(f"{name}: expected float metres or uint16 millimetres, got dtype {d.dtype}")
    if d.shape != (intr.height, intr.width):
        raise InputError(f"{name}: expected shape ({intr.height}, {intr.width}) like the image, got {d.shape}")
    d[~np.isfinite(d)] = 0.0  # REP 118: NaN / +-Inf mark invalid pixels (d is our own copy)
    if np.any(d < 0):
        raise InputError(f"{name}: contains negative depth values")
    valid = d > 0
    share = np.count_nonzero(valid) / valid.size  # valid.mean(): the exact count over the size
    if share < MIN_VALID_FRACTION:
        raise InputError(f"{name}: only {100 * share:.0f}% of pixels are valid (need {100 * MIN_VALID_FRACTION:.0f}%)")
    lo, hi = DEPTH_RANGE
    vmin, vmax = np.min(d, where=valid, initial=np.inf), np.max(d, where=valid, initial=-np.inf)  # of d[valid]
    if vmin < lo or vmax > hi:
        raise InputError(
            f"{name}: valid depth must lie in [{lo}, {hi}] m, got [{vmin:.3f}, {vmax:.3f}]"
            " (millimetres stored as float?)"
        )
    return d


def read_image(path: str | Path, intr: Intrinsics, encoding: str = "rgb8") -> np.ndarray:
    """Read and validate a PNG/JPEG colour file (size from its header first); RGB uint8 (H, W, 3).

    ``encoding='bgr8'`` swaps the channels of a file whose colours were written swapped.
    """
    p = Path(path)
    img = load_image(p, size=(intr.width, intr.height))
    return check_image(img, intr, name=str(p), encoding=encoding)


def read_depth(path: str | Path, intr: Intrinsics) -> np.ndarray:
    """Read and validate a depth ``.npy`` (header shape checked first, never unpickled); (H, W) metres.

    The one depth loader of ``plan`` and ``verify-plan``; errors name the file.
    """
    p = Path(path)
    return check_depth(load_npy(p, what="depth", shape=(intr.height, intr.width)), intr, name=str(p))
