"""Stage 3's tier one: lower bounds from the sphere model, for all check poses at once.

The spheres of :mod:`deepmp_edge.safety.spheres` enclose every geometry, so for each check pose
and geometry (one vectorised pass, no loop in Python over poses) this module bounds from below
- the height of each sphere's lowest point above the table plane,
- its distance to the phantom: ``c_z - r - H`` with H an upper bound of every phantom triangle's
  height over the square footprint of half side ``r + reach`` around the centre (a 2-D
  range-maximum table over a 3 mm grid, :class:`HeightBound`, built once per scene), valid up
  to ``reach``,
- the gap between spheres of the SRDF's self-collision pairs (``|c_a - c_b| - r_a - r_b``).

One bounding ball per geometry is tried first, its spheres only where that ball comes near.
A (pose, geometry) whose bound clears the rule's limit by ``SPHERE_MARGIN`` needs no mesh
check; tier one never refuses and never accepts on its own where a sphere comes within the
margin. :func:`box_bounds` is the previous filter (every vertex posed, axis-aligned boxes),
kept as the benchmark's reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from deepmp_edge.safety.mesh_tier import posed_vertices
from deepmp_edge.safety.robot_geometry import RobotGeometry
from deepmp_edge.safety.scene import RASTER_RES, Scene
from deepmp_edge.safety.spheres import SPHERE_MARGIN, SphereModel

__all__ = ["posed_centres", "HeightBound", "height_bound", "phantom_gap", "self_gap", "SphereBounds",
           "sphere_bounds", "box_bounds"]


def posed_centres(centres: np.ndarray, joints: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """World positions of joint-frame points, shape (K, S, 3), for centres (S, 3), their parent
    joints (S,) and joint poses (K, J, 4, 4). One (3K x 3) x (3 x S_j) product per joint."""
    k = poses.shape[0]
    out = np.empty((k, len(centres), 3))
    for j in np.unique(joints):
        sel = np.flatnonzero(joints == j)
        m = poses[:, j, :3]  # [K, 3, 4]
        w = (m[:, :, :3].reshape(-1, 3) @ centres[sel].T).reshape(k, 3, len(sel))  # [K, 3, S_j]
        out[:, sel] = w.transpose(0, 2, 1) + m[:, None, :, 3]
    return out


@dataclass(frozen=True, eq=False)
class HeightBound:
    """Upper bound of the phantom's height over any axis-aligned rectangle of grid cells.

    ``cell_max[i, j]`` bounds every phantom triangle point over cell (i, j) (triangles' boxes
    grown by one raster cell, so the scene's interpolated height field is bounded too; -inf
    where no triangle is near); ``table[a][b]`` is the maximum over blocks of 2^a x 2^b cells
    (a 2-D sparse table: any rectangle is covered by four blocks).
    """

    origin: np.ndarray
    res: float
    shape: tuple
    table: tuple
    flat: np.ndarray = None
    offsets: np.ndarray = None
    widths: np.ndarray = None

    def __post_init__(self) -> None:
        sizes = np.array([[t.size for t in lv] for lv in self.table])
        offsets = np.concatenate([[0], np.cumsum(sizes.ravel())[:-1]]).reshape(sizes.shape)
        widths = np.array([[t.shape[1] for t in lv] for lv in self.table])
        flat = np.concatenate([t.ravel() for lv in self.table for t in lv])
        for a in (flat, offsets, widths):
            a.setflags(write=False)
        object.__setattr__(self, "flat", flat)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "widths", widths)

    def max_over(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Bound over the xy boxes [lo, hi] (P, 2) each; -inf for boxes off the grid."""
        nx, ny = self.shape
        i0 = np.floor((lo - self.origin) / self.res).astype(np.int64)
        i1 = np.floor((hi - self.origin) / self.res).astype(np.int64)
        off = (i1[:, 0] < 0) | (i1[:, 1] < 0) | (i0[:, 0] >= nx) | (i0[:, 1] >= ny)
        a0, b0 = np.clip(i0[:, 0], 0, nx - 1), np.clip(i0[:, 1], 0, ny - 1)
        a1, b1 = np.clip(i1[:, 0], 0, nx - 1), np.clip(i1[:, 1], 0, ny - 1)
        la = _LOG2[a1 - a0 + 1] if nx < len(_LOG2) else np.floor(np.log2(a1 - a0 + 1)).astype(np.int64)
        lb = _LOG2[b1 - b0 + 1] if ny < len(_LOG2) else np.floor(np.log2(b1 - b0 + 1)).astype(np.int64)
        base, width = self.offsets[la, lb], self.widths[la, lb]
        xb, yb = a1 - (1 << la) + 1, b1 - (1 << lb) + 1
        f = self.flat
        out = np.maximum(np.maximum(f[base + a0 * width + b0], f[base + a0 * width + yb]),
                         np.maximum(f[base + xb * width + b0], f[base + xb * width + yb]))
        out[off] = -np.inf
        return out


_LOG2 = np.concatenate([[0], np.floor(np.log2(np.arange(1, 4097))).astype(np.int64)])


@lru_cache(maxsize=4)
def height_bound(scene: Scene, res: float = RASTER_RES) -> HeightBound:
    """The :class:`HeightBound` of a scene's phantom (cached per scene object)."""
    v, f = scene.phantom_vertices, scene.phantom_faces
    if len(f) == 0:
        return HeightBound(np.zeros(2), res, (1, 1), ((np.full((1, 1), -np.inf),),))
    tri = v[f]
    grow = RASTER_RES + 1e-9
    lo_t, hi_t = tri[:, :, :2].min(axis=1) - grow, tri[:, :, :2].max(axis=1) + grow  # [F, 2]
    ztop = tri[:, :, 2].max(axis=1)
    origin = lo_t.min(axis=0)
    n = np.floor((hi_t.max(axis=0) - origin) / res).astype(np.int64) + 1
    c0 = np.floor((lo_t - origin) / res).astype(np.int64)
    c1 = np.minimum(np.floor((hi_t - origin) / res).astype(np.int64), n - 1)
    cnt = c1 - c0 + 1
    per = cnt[:, 0] * cnt[:, 1]
    tid = np.repeat(np.arange(len(f)), per)
    k = np.arange(len(tid)) - np.repeat(np.cumsum(per) - per, per)
    gx = c0[tid, 0] + k // cnt[tid, 1]
    gy = c0[tid, 1] + k % cnt[tid, 1]
    cell = np.full(int(n[0] * n[1]), -np.inf)
    np.maximum.at(cell, gx * n[1] + gy, ztop[tid])
    base = cell.reshape(n[0], n[1])
    levels = []
    row = base
    for p in range(int(np.floor(np.log2(n[0]))) + 1):
        if p:
            row = np.maximum(row[:-(1 << (p - 1))], row[(1 << (p - 1)):])
        cols = [row]
        col = row
        for q in range(1, int(np.floor(np.log2(n[1]))) + 1):
            col = np.maximum(col[:, :-(1 << (q - 1))], col[:, (1 << (q - 1)):])
            cols.append(col)
        levels.append(tuple(cols))
    for lv in levels:
        for t in lv:
            t.setflags(write=False)
    return HeightBound(origin=origin, res=float(res), shape=(int(n[0]), int(n[1])), table=tuple(levels))


def phantom_gap(bound: HeightBound, centres: np.ndarray, radii: np.ndarray, reach: float) -> np.ndarray:
    """Lower bound of each sphere's distance to the phantom, valid up to ``reach``, shape (...,).

    For centres (..., 3) and radii broadcastable to (...,): ``min(reach, c_z - r - H)`` with H the
    bound of the phantom's height over the square of half side ``r + reach`` around the centre.
    Proof: a phantom point inside the square lies at least ``c_z - H`` below the centre, one
    outside it lies more than ``r + reach`` away horizontally.
    """
    c = np.asarray(centres, dtype=float)
    shp = c.shape[:-1]
    r = np.broadcast_to(radii, shp).reshape(-1)
    c = c.reshape(-1, 3)
    half = (r + reach)[:, None]
    h = bound.max_over(c[:, :2] - half, c[:, :2] + half)
    return np.minimum(reach, c[:, 2] - r - h).reshape(shp)


def self_gap(centres: np.ndarray, model: SphereModel, pairs: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Smallest sphere-sphere gap of geometry pairs ``pairs[cols]`` at poses ``rows``, shape (M,).

    centres : array, shape (K, S, 3), posed sphere centres; rows, cols : arrays (M,)
    A positive gap proves the two geometries do not touch at that pose.
    """
    out = np.full(len(rows), np.inf)
    for p in np.unique(cols):
        sel = np.flatnonzero(cols == p)
        a, b = int(pairs[p, 0]), int(pairs[p, 1])
        sa = slice(model.starts[a], model.starts[a] + model.counts[a])
        sb = slice(model.starts[b], model.starts[b] + model.counts[b])
        ca, cb = centres[rows[sel], sa], centres[rows[sel], sb]  # [m, na, 3], [m, nb, 3]
        d = np.sqrt(((ca[:, :, None] - cb[:, None]) ** 2).sum(axis=3))
        d -= model.radii[sa][None, :, None] + model.radii[sb][None, None, :]
        out[sel] = d.reshape(len(sel), -1).min(axis=1)
    return out


@dataclass(frozen=True)
class SphereBounds:
    """Tier one's lower bounds at K check poses (metres).

    Attributes
    ----------
    table : array, shape (K, G)
        Height of each geometry's lowest sphere point above the table.
    phantom : array, shape (K, G)
        Distance of each geometry's spheres to the phantom, valid up to ``reach`` (+inf without
        a phantom).
    self_pairs : array, shape (K, P)
        Sphere gap of each self-collision pair (> 0: they do not touch).
    reach : float
    """

    table: np.ndarray
    phantom: np.ndarray
    self_pairs: np.ndarray
    reach: float


def sphere_bounds(poses: np.ndarray, scene: Scene, geo: RobotGeometry, model: SphereModel,
                  near_table: np.ndarray, near_phantom: np.ndarray, reach: float) -> SphereBounds:
    """Tier one for all check poses at once.

    Parameters
    ----------
    poses : array, shape (K, 8, 4, 4)
    near_table, near_phantom : arrays, shape (G,)
        Thresholds under which a geometry's bounding ball is refined to its spheres (the rule's
        limit plus the margin): above them the one-ball bound already proves the rule.
    reach : float
        Phantom distances are bounded up to this (>= every phantom threshold).
    """
    k_n, ng = len(poses), len(geo.names)
    c3 = _posed_by_joint(model, poses)  # [K, 3, S], every sphere at once
    centres = c3.transpose(0, 2, 1)  # [K, S, 3] (a view)
    r = model.radii
    bc = posed_centres(model.bound_centres, np.asarray(geo.joints), poses)  # [K, G, 3]
    br = model.bound_radii
    lo = np.minimum.reduceat(c3 - r, model.starts, axis=2).transpose(0, 2, 1)  # [K, G, 3] sphere-set boxes
    hi = np.maximum.reduceat(c3 + r, model.starts, axis=2).transpose(0, 2, 1)
    table = lo[:, :, 2] - scene.table_height  # [K, G] lowest sphere point above the table
    phantom = np.full((k_n, ng), np.inf)
    if scene.has_phantom:
        hb = height_bound(scene)
        plo, phi_ = scene.phantom_bounds
        # two lower bounds of the distance, the larger holds: the spheres' box vs the phantom's
        # box (good far away) and the height-field bound (tight near the skin, up to reach)
        box = np.maximum(np.maximum(plo - hi, lo - phi_), 0.0).max(axis=2)  # [K, G]
        phantom = np.maximum(phantom_gap(hb, bc, br[None], reach), box)  # one ball per geometry first
        rows, cols = np.nonzero(phantom < near_phantom[None])
        if len(rows):
            # refine: every sphere of the flagged geometries at the flagged poses
            counts = model.counts[cols]
            idx = np.repeat(model.starts[cols], counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
            gap = phantom_gap(hb, centres[np.repeat(rows, counts), idx], r[idx], reach)  # [M]
            seg = np.concatenate([[0], np.cumsum(counts)[:-1]])
            phantom[rows, cols] = np.maximum(np.minimum.reduceat(gap, seg), box[rows, cols])
    pairs = geo.self_pairs
    pa, pb = pairs[:, 0], pairs[:, 1]
    selfg = np.sqrt(((bc[:, pa] - bc[:, pb]) ** 2).sum(axis=2)) - br[pa] - br[pb]  # [K, P]
    apart = np.any((lo[:, pa] > hi[:, pb]) | (lo[:, pb] > hi[:, pa]), axis=2)  # sphere-set boxes apart
    selfg = np.where(apart & (selfg < SPHERE_MARGIN), SPHERE_MARGIN, selfg)
    rows, cols = np.nonzero(selfg < SPHERE_MARGIN)
    if len(rows):
        selfg[rows, cols] = self_gap(centres, model, pairs, rows, cols)
    return SphereBounds(table=table, phantom=phantom, self_pairs=selfg, reach=float(reach))


def _posed_by_joint(model: SphereModel, poses: np.ndarray) -> np.ndarray:
    """World sphere centres (K, 3, S): one (3K x 3) x (3 x S_j) product per joint (spheres are
    grouped by geometry and geometries by joint, so each joint's spheres are one slice)."""
    k = len(poses)
    out = np.empty((k, 3, len(model.radii)))
    edges = np.flatnonzero(np.diff(model.joints)) + 1
    for a, b in zip(np.r_[0, edges], np.r_[edges, len(model.joints)]):
        m = poses[:, model.joints[a], :3]  # [K, 3, 4]
        out[:, :, a:b] = (m[:, :, :3].reshape(-1, 3) @ model.centres[a:b].T).reshape(k, 3, b - a) + m[:, :, 3:]
    return out


def box_bounds(poses: np.ndarray, scene: Scene, geo: RobotGeometry) -> SphereBounds:
    """The previous filter, kept as the reference: every vertex posed at every pose; exact table
    heights, the gap between each geometry's and the phantom's axis-aligned boxes, box overlap
    of the self-collision pairs (-1 overlap, +1 apart)."""
    verts = posed_vertices(geo, poses)  # [K, Nv, 3]
    counts = np.array([len(v) for v in geo.vertices])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    lo = np.minimum.reduceat(verts, starts, axis=1)  # [K, G, 3]
    hi = np.maximum.reduceat(verts, starts, axis=1)
    table = lo[:, :, 2] - scene.table_height
    phantom = np.full(table.shape, np.inf)
    if scene.has_phantom:
        plo, phi_ = scene.phantom_bounds
        phantom = np.maximum(np.maximum(plo - hi, lo - phi_), 0.0).max(axis=2)
    pa, pb = geo.self_pairs[:, 0], geo.self_pairs[:, 1]
    overlap = np.all((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] <= hi[:, pa]), axis=2)
    return SphereBounds(table=table, phantom=phantom, self_pairs=np.where(overlap, -1.0, 1.0), reach=np.inf)

