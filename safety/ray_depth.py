"""Depth of points below a triangle surface by vertical ray casting (stage 6's contact depth).

Independent of the scene's height-field raster: each point's vertical line is intersected with
every triangle whose footprint holds it (barycentric test), the highest hit is the top surface.
Points outside every triangle are measured against the (horizontal) table plane.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.order_stats import median
__all__ = ["vertical_depth", "normal_depth"]


class _Cells:
    """Faces binned on a square grid by their xy bounding boxes (each face in every cell its box,
    grown by 1e-12, overlaps): a point's candidates are the faces of its cell, a superset of the
    faces whose box holds it (floor is monotone), in face order."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        lo, hi = lo - 1e-12, hi + 1e-12
        self.res = max(float(median((hi - lo).max(axis=1))), 1e-6)
        self.origin = lo.min(axis=0)
        c0 = np.floor((lo - self.origin) / self.res).astype(np.int64)
        c1 = np.floor((hi - self.origin) / self.res).astype(np.int64)
        self.shape = c1.max(axis=0) + 1
        cnt = c1 - c0 + 1
        per = cnt[:, 0] * cnt[:, 1]
        fid = np.repeat(np.arange(len(lo)), per)
        k = np.arange(len(fid)) - np.repeat(np.cumsum(per) - per, per)
        cell = (c0[fid, 0] + k // cnt[fid, 1]) * self.shape[1] + c0[fid, 1] + k % cnt[fid, 1]
        order = np.argsort(cell, kind="stable")  # by cell, faces ascending within a cell
        self.faces = fid[order]
        self.count = np.bincount(cell, minlength=int(self.shape[0] * self.shape[1]))
        self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]])

    def candidates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point index, face index) pairs, by point then face."""
        with np.errstate(invalid="ignore"):
            g = np.floor((xy - self.origin) / self.res)
        g = np.minimum(np.maximum(np.nan_to_num(g, nan=-1.0, posinf=-1.0, neginf=-1.0), -1), self.shape - 1).astype(np.int64)
        off = (g < 0).any(axis=1)  # off the grid: outside every face's box
        cell = np.where(off, 0, g[:, 0] * self.shape[1] + g[:, 1])
        n = np.where(off, 0, self.count[cell])
        pi = np.repeat(np.arange(len(xy)), n)
        k = np.arange(len(pi)) - np.repeat(np.cumsum(n) - n, n)
        return pi, self.faces[self.start[cell[pi]] + k]


_INDEX: dict = {}


def _face_index(vertices: np.ndarray, faces: np.ndarray):
    """The triangles (F, 3, 3), their xy boxes lo, hi (F, 2) and their :class:`_Cells`; kept for
    read-only arrays (a scene's), keyed by the arrays themselves (at most four kept)."""
    key = (id(vertices), id(faces))
    hit = _INDEX.get(key)
    if hit is not None and hit[0] is vertices and hit[1] is faces:
        return hit[2]
    tri = vertices[faces]  # [F, 3, 3]
    lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
    out = (tri, lo, hi, _Cells(lo, hi))
    if not vertices.flags.writeable and not faces.flags.writeable:
        if len(_INDEX) >= 4:
            _INDEX.pop(next(iter(_INDEX)))
        _INDEX[key] = (vertices, faces, out)
    return out


def _top_hits(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray, table: float) -> tuple[np.ndarray, np.ndarray]:
    """Highest surface above each point by vertical ray casting: (top z (P,), face index or -1)."""
    top = np.full(len(p), table)
    face = np.full(len(p), -1)
    if len(faces):
        tri, lo, hi, cells = _face_index(vertices, faces)
        pi, fi = cells.candidates(p[:, :2])  # (point, face) pairs whose cell the point is in
        inside = np.all((p[pi, :2] >= lo[fi] - 1e-12) & (p[pi, :2] <= hi[fi] + 1e-12), axis=1)
        pi, fi = pi[inside], fi[inside]  # candidate (point, face) pairs, by point then face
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
