"""Procedural textures of the renderer: smooth value noise and the table's albedo.

:func:`value_noise` is bicubically upsampled Gaussian noise on a coarse grid (skin mottling,
speckle, depth wobble and holes use it); :func:`table_albedo` gives the table one of
:data:`TABLE_COLOURS` with a wood-like grain and blotches anchored in the world (so the texture
moves with the table, not the camera).
"""

from __future__ import annotations

import numpy as np

__all__ = ["TABLE_COLOURS", "table_albedo", "value_noise"]

#: Base colours (linear RGB) a table is drawn from.
TABLE_COLOURS = (
    (0.62, 0.46, 0.30),  # light wood
    (0.50, 0.36, 0.24),  # darker wood
    (0.55, 0.56, 0.58),  # grey laminate
    (0.70, 0.70, 0.68),  # white laminate
    (0.36, 0.40, 0.45),  # blue-grey mat
)


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Smooth noise in about [-1, 1] of ``shape`` from a random grid of ``cells`` (bicubic)."""
    import cv2

    grid = rng.standard_normal(cells).astype(np.float32)
    return cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def table_albedo(rng: np.random.Generator, geo: dict, h: int, w: int) -> np.ndarray:
    """Full-frame table albedo (H*W, 3): random base colour, wood-like grain and blotches."""
    import cv2

    base = np.asarray(TABLE_COLOURS[rng.integers(len(TABLE_COLOURS))]) * rng.uniform(0.9, 1.1, 3)
    blotch = value_noise(rng, (256, 256), (10, 10))
    b = cv2.remap(blotch, geo["mapx"], geo["mapy"], cv2.INTER_LINEAR).reshape(-1)
    grain_dir = rng.uniform(0, np.pi)
    period = rng.uniform(0.004, 0.012)
    xy = geo["table_xy"]
    along = xy[:, 0] * np.float32(np.cos(grain_dir) * 2 * np.pi / period) + xy[:, 1] * np.float32(
        np.sin(grain_dir) * 2 * np.pi / period)
    tex = 1.0 + np.float32(rng.uniform(0.03, 0.09)) * b + np.sin(along + 3.0 * b) * np.float32(rng.uniform(0.0, 0.06))
    return base.astype(np.float32)[None] * tex[:, None]
