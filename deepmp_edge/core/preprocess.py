"""The one preprocessing of deep-MP inputs, shared by dataset generation, training and runtime.

Images: RGB uint8 (H, W, 3) -> float32 (3, 256, 256) in [0, 1], channels first, resized with
area averaging. WPP target: a brown disk drawn on the 256x256 image at the target pixel, and the
pixel itself as an extra network input, encoded as the model card records
(:data:`TARGET_ENCODINGS`; cards without a record use ``'pixel'``, the pixel scaled to [0, 1]):

``pixel``         (u, v) / 256, width 2 (the paper's input; the committed zoo's WPP models)
``fourier``       (u, v) / 256 and sin/cos of 2 pi f (u, v) / 256 for f in :data:`FOURIER_FREQUENCIES`,
                  width 18 (a ReLU head cannot fit a sharp function of a raw [0, 1] input)
``nipple-polar``  the target relative to the nipple's pixel: offset / :data:`POLAR_SCALE`, its
                  length, and cos/sin of k times its angle for k = 1, 2, 3, width 9 (the wedge
                  path's direction and reach, independent of where the phantom lies)
``polar+fourier`` both of the above side by side, width 27: the wedge relative to the nipple AND
                  where it ends in the image (the end's position, which the offset alone loses)

Point clouds: the depth image
back-projected with the shared camera model into the base frame, cropped to the workspace above
the table and subsampled deterministically to a fixed number of points.

Bump :data:`PREPROCESS_VERSION` whenever any output of this module changes for the same input;
the zoo records it and the runtime refuses a model trained with another version.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.camera import Intrinsics, depth_to_points, transform_points
from deepmp_edge.core.validate import as_array

__all__ = [
    "PREPROCESS_VERSION",
    "IMAGE_SIZE",
    "N_POINTS",
    "TARGET_COLOUR",
    "TARGET_RADIUS",
    "draw_target",
    "resize_image",
    "image_tensor",
    "target_tensor",
    "target_width",
    "target_encoding_of",
    "TARGET_ENCODINGS",
    "DEFAULT_TARGET_ENCODING",
    "FOURIER_FREQUENCIES",
    "POLAR_SCALE",
    "NIPPLE_ENCODINGS",
    "point_cloud",
]

PREPROCESS_VERSION = 1
IMAGE_SIZE = 256
N_POINTS = 1024
#: RGB of the brown target disk drawn on WPP images, and its radius in 256x256 pixels.
TARGET_COLOUR = (120, 72, 36)
TARGET_RADIUS = 5
#: Workspace box in the base frame kept for point clouds (metres): x, y ranges and heights
#: from just above the table (drops the table itself) to 20 cm.
CLOUD_BOX = ((0.2, 0.8), (-0.45, 0.3), (0.004, 0.2))


def _check_rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 RGB, got dtype {img.dtype}")
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected shape (H, W, 3), got {img.shape}")
    return img


def resize_image(image: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> RGB uint8 (256, 256, 3) by area averaging (no-op at 256x256)."""
    import cv2

    img = _check_rgb(image)
    if img.shape[:2] == (IMAGE_SIZE, IMAGE_SIZE):
        return img.copy()
    return cv2.resize(img, (IMAGE_SIZE, IMAGE_SIZE), interpolation=cv2.INTER_AREA)


def draw_target(image256: np.ndarray, target_uv: np.ndarray) -> np.ndarray:
    """Draw the brown WPP target disk on a 256x256 RGB image (returns a copy).

    Parameters
    ----------
    image256 : array, shape (256, 256, 3), uint8
    target_uv : array, shape (2,), pixel (u, v) in the 256x256 image
    """
    import cv2

    img = _check_rgb(image256)
    if img.shape[:2] != (IMAGE_SIZE, IMAGE_SIZE):
        raise ValueError(f"image256: expected shape (256, 256, 3), got {img.shape}")
    uv = as_array("target_uv", target_uv, shape=(2,))
    out = img.copy()
    cv2.circle(out, (int(round(uv[0])), int(round(uv[1]))), TARGET_RADIUS, TARGET_COLOUR, -1, cv2.LINE_AA)
    return out


def image_tensor(images: np.ndarray) -> np.ndarray:
    """Network image input from RGB uint8 images.

    Parameters
    ----------
    images : array, shape (H, W, 3) or (B, H, W, 3), uint8, any size

    Returns
    -------
    x : array, shape (B, 3, 256, 256), float32 in [0, 1]
    """
    imgs = np.asarray(images)
    batch = imgs[None] if imgs.ndim == 3 else imgs
    if batch.ndim != 4:
        raise ValueError(f"images: expected (H, W, 3) or (B, H, W, 3), got {imgs.shape}")
    out = np.empty((len(batch), 3, IMAGE_SIZE, IMAGE_SIZE), dtype=np.float32)
    for i, img in enumerate(batch):  # resize is per image in OpenCV
        out[i] = resize_image(img).transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)
    return out


#: Target encodings (see the module docstring) and their input widths.
TARGET_ENCODINGS = {"pixel": 2, "fourier": 18, "nipple-polar": 9, "polar+fourier": 27}
#: The encodings that need the nipple's pixel.
NIPPLE_ENCODINGS = ("nipple-polar", "polar+fourier")
#: The encoding of a model card that records none (every model trained before the record existed).
DEFAULT_TARGET_ENCODING = "pixel"
#: Frequencies (cycles per image width) of the ``fourier`` encoding.
FOURIER_FREQUENCIES = (1, 2, 4, 8)
#: Offsets of the ``nipple-polar`` encoding are divided by this (256-image pixels; about a
#: phantom radius at the home pose).
POLAR_SCALE = 64.0


def target_width(encoding: str = DEFAULT_TARGET_ENCODING) -> int:
    """Width of the target input of ``encoding``."""
    try:
        return TARGET_ENCODINGS[encoding]
    except KeyError:
        raise ValueError(f"encoding: expected one of {sorted(TARGET_ENCODINGS)}, got {encoding!r}") from None


def target_encoding_of(card: dict) -> str:
    """The target encoding a model card records (``target_encoding.name``), else the default."""
    rec = card.get("target_encoding") if isinstance(card, dict) else None
    name = rec.get("name") if isinstance(rec, dict) else rec
    name = DEFAULT_TARGET_ENCODING if name is None else str(name)
    target_width(name)
    return name


def target_tensor(target_uv: np.ndarray, encoding: str = DEFAULT_TARGET_ENCODING,
                  nipple_uv: np.ndarray | None = None) -> np.ndarray:
    """Network target input from target pixels.

    Parameters
    ----------
    target_uv : array, shape (2,) or (B, 2), pixels in the 256x256 image
    encoding : one of :data:`TARGET_ENCODINGS` (the model card's; default ``'pixel'``)
    nipple_uv : array, shape (2,) or (B, 2), the nipple's pixel (:data:`NIPPLE_ENCODINGS` only)

    Returns
    -------
    x : array, shape (B, target_width(encoding)), float32
    """
    width = target_width(encoding)
    uv = as_array("target_uv", target_uv, ndim=(1, 2)).reshape(-1, 2)
    x = uv / IMAGE_SIZE
    parts = []
    if encoding in NIPPLE_ENCODINGS:
        if nipple_uv is None:
            raise ValueError(f"nipple_uv: the {encoding} target encoding needs the nipple's pixel")
        nip = as_array("nipple_uv", nipple_uv, ndim=(1, 2)).reshape(-1, 2)
        if len(nip) not in (1, len(uv)):
            raise ValueError(f"nipple_uv: expected 1 or {len(uv)} pixels, got {len(nip)}")
        d = (uv - nip) / POLAR_SCALE
        r = np.linalg.norm(d, axis=1, keepdims=True)
        th = np.arctan2(d[:, 1], d[:, 0])[:, None]
        k = np.array([1.0, 2.0, 3.0])[None]
        parts.append(np.concatenate([d, r, np.cos(k * th), np.sin(k * th)], axis=1))
    if encoding in ("fourier", "polar+fourier"):
        ang = 2 * np.pi * x[:, None, :] * np.asarray(FOURIER_FREQUENCIES, float)[None, :, None]  # (B, F, 2)
        parts.append(np.concatenate([x, np.sin(ang).reshape(len(x), -1), np.cos(ang).reshape(len(x), -1)], axis=1))
    if encoding == "pixel":
        parts.append(x)
    out = np.concatenate(parts, axis=1)
    assert out.shape[1] == width
    return out.astype(np.float32)


def point_cloud(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, n_points: int = N_POINTS) -> np.ndarray:
    """Network point-cloud input from one depth image.

    The depth (metres, 0 = invalid) is back-projected, moved to the base frame with
    ``extrinsics`` (base <- camera optical), cropped to :data:`CLOUD_BOX`, and ``n_points``
    points are taken at evenly spaced ranks of a fixed ordering (row-major pixel order), so the
    same image always gives the same cloud. Too few points are repeated cyclically.

    Returns
    -------
    points : array, shape (n_points, 3), float32, base frame, metres
    """
    cam, _ = depth_to_points(depth, intr, stride=2)
    pts = transform_points(extrinsics, cam)
    (x0, x1), (y0, y1), (z0, z1) = CLOUD_BOX
    keep = (pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1)
    keep &= (pts[:, 2] > z0) & (pts[:, 2] < z1)
    pts = pts[keep]
    if len(pts) == 0:
        return np.zeros((n_points, 3), dtype=np.float32)
    idx = np.floor(np.arange(n_points) * (len(pts) / n_points)).astype(int) % len(pts)
    return pts[idx].astype(np.float32)
