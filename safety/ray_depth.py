"""Depth of points below a triangle surface by vertical ray casting (stage 6's contact depth).

Independent of the scene's height-field raster: each point's vertical line is intersected with
every triangle whose footprint holds it (barycentric test), the highest hit is the top surface.
Points outside every triangle are measured against the (horizontal) table plane.
"""

from __future__ import annotations

import numpy as np

__all__ = ["vertical_depth", "normal_depth"]


def _top_hits(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray, table: float) -> tuple[np.ndarray, np.ndarray]:
    """Highest surface above each point by vertical ray casting: (top z (P,), face index or -1)."""
    top = np.full(len(p), table)
    face = np.full(len(p), -1)
    if len(faces):
        tri = vertices[faces]  # [F, 3, 3]
        lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
        inside = np.all((p[:, None, :2] >= lo[None] - 1e-12) & (p[:, None, :2] <= hi[None] + 1e-12), axis=2)
        pi, fi = np.nonzero(inside)  # candidate (point, face) pairs
        a, b, c = tri[fi, 0], tri[fi, 1], tri[fi, 2]
        x, y = p[pi, 0], p[pi, 1]
        det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        ok = np.abs(det) > 1e-15
        det = np.where(ok, det, 1.0)
        l1 = ((b[:, 1] - c[:, 1]) * (x - c[:, 0]) + (c[:, 0] - b[:, 0]) * (y - c[:, 1])) / det
        l2 = ((c[:, 1] - a[:, 1]) * (x - c[:, 0]) + (a[:, 0] - c[:, 0]) * (y - c[:, 1])) / det
        l3 = 1 - l1 - l2
        hit = ok & (l1 >= -1e-9) & (l2 >= -1e-9) & (l3 >= -1e-9)
        z = l1 * a[:, 2] + l2 * b[:, 2] + l3 * c[:, 2]
        pi, fi, z = pi[hit], fi[hit], z[hit]
        if len(pi) == 0:
            return top, face
        order = np.lexsort((z, pi))  # by point, then height: the last of each point is its top
        last = np.r_[pi[order][1:] != pi[order][:-1], True]
        sel = order[last]
        better = z[sel] > top[pi[sel]]
        top[pi[sel][better]] = z[sel][better]
        face[pi[sel][better]] = fi[sel][better]
    return top, face


def vertical_depth(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, table: float) -> np.ndarray:
    """Depth below the top surface by vertical ray casting on triangles, shape (P,).

    Points outside every triangle's footprint get their depth below the table plane.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    return _top_hits(p, vertices, faces, table)[0] - p[:, 2]


def normal_depth(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, table: float) -> np.ndarray:
    """Depth below the top surface along the normal of the triangle hit by a vertical ray, (P,).

    The perpendicular distance to that triangle's plane: the vertical depth times |n_z|.
    Points outside every triangle are measured against the (horizontal) table plane.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    top, face = _top_hits(p, vertices, faces, table)
    cos = np.ones(len(p))
    hit = face >= 0
    if hit.any():
        tri = vertices[faces[face[hit]]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        cos[hit] = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-15)
    return (top - p[:, 2]) * cos
