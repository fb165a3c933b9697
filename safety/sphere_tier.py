"""Stage 3's tier one: lower bounds from the sphere model, for all check poses at once.

The spheres of :mod:`deepmp_edge.safety.spheres` enclose every geometry, so for each check pose
and geometry (one vectorised pass, no loop in Python over poses) this module bounds from below
- the height of each sphere's lowest point above the table plane,
- its distance to the phantom: ``c_z - r - H`` with H an upper bound of every phantom triangle's
  height over the square footprint of half side ``r + reach`` around the centre (a 2-D range-maximum
  table over a 3 mm grid, :class:`HeightBound`, built once per scene), valid up to ``reach``,
- the gap between spheres of the SRDF's self-collision pairs (``|c_a - c_b| - r_a - r_b``).

:class:`TierOne` works on demand, per geometry: one bounding ball and the geometry's vertex
box in its joint frame (posed: its lowest point is exact for a box, its world extent holds the
geometry) at every pose first, its spheres only at the poses where those do not clear the
rule; the phantom bound is asked up to the reach the rule needs (its clearance plus the
margin), since the height field's footprint, and so the bound's slack on a slope, grows with
it. A (pose, geometry) whose bound clears the rule's limit by ``SPHERE_MARGIN`` needs no mesh
check; tier one never refuses and never accepts on its own where a sphere comes within the
margin. :func:`sphere_bounds` evaluates it everywhere (the tests' view); :func:`box_bounds` is
the previous filter (every vertex posed, axis-aligned boxes), kept as the benchmark's reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.safety.mesh_tier import posed_vertices
from deepmp_edge.safety.robot_geometry import RobotGeometry, max3, max_rows, min_rows, norm3
from deepmp_edge.safety.scene import RASTER_RES, Scene
from deepmp_edge.safety.spheres import SPHERE_MARGIN, SphereModel

__all__ = ["posed_centres", "HeightBound", "height_bound", "phantom_gap", "SphereBounds", "TierOne",
           "FullBounds", "sphere_bounds", "box_bounds"]


def posed_centres(centres: np.ndarray, joints: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """World positions of joint-frame points, shape (K, S, 3), for centres (S, 3), their parent
    joints (S,) and joint poses (K, J, 4, 4). One (3K x 3) x (3 x S_j) product per joint."""
    k = poses.shape[0]
    out = np.empty((k, len(centres), 3))
    for j in unique_sorted(joints):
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
    _offsets_flat: np.ndarray = None
    _widths_flat: np.ndarray = None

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
        object.__setattr__(self, "_offsets_flat", offsets.ravel())
        object.__setattr__(self, "_widths_flat", widths.ravel())

    def max_over(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Bound over the xy boxes [lo, hi] (P, 2) each; -inf for boxes off the grid."""
        return self.max_in(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])

    def max_in(self, x_lo: np.ndarray, y_lo: np.ndarray, x_hi: np.ndarray, y_hi: np.ndarray) -> np.ndarray:
        """:meth:`max_over` of the boxes given by their coordinates, each (P,) (one column at a
        time: numpy's small-axis reductions and 2-D gathers cost several times the arithmetic)."""
        nx, ny = self.shape
        (ox, oy), res = self.origin, self.res
        a0 = np.floor((x_lo - ox) / res).astype(np.int64)
        b0 = np.floor((y_lo - oy) / res).astype(np.int64)
        a1 = np.floor((x_hi - ox) / res).astype(np.int64)
        b1 = np.floor((y_hi - oy) / res).astype(np.int64)
        off = (a1 < 0) | (b1 < 0) | (a0 >= nx) | (b0 >= ny)
        for v, top in ((a0, nx - 1), (b0, ny - 1), (a1, nx - 1), (b1, ny - 1)):  # clipped to the grid
            np.minimum(np.maximum(v, 0, out=v), top, out=v)  # in place (np.clip's values)
        if max(nx, ny) < len(_LOG2):
            la, lb = _LOG2[a1 - a0 + 1], _LOG2[b1 - b0 + 1]
        else:
            la, lb = np.floor(np.log2(a1 - a0 + 1)).astype(np.int64), np.floor(np.log2(b1 - b0 + 1)).astype(np.int64)
        level = la * self.offsets.shape[1] + lb  # block 2^la x 2^lb: table level (la, lb)
        base, width = self._offsets_flat[level], self._widths_flat[level]
        xb, yb = a1 - (1 << la) + 1, b1 - (1 << lb) + 1
        r0, r1 = base + a0 * width, base + xb * width  # the four blocks' rows
        f = self.flat
        out = np.maximum(np.maximum(f[r0 + b0], f[r0 + yb]), np.maximum(f[r1 + b0], f[r1 + yb]))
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
    half = r + reach
    x, y = c[:, 0], c[:, 1]
    h = bound.max_in(x - half, y - half, x + half, y + half)
    return np.minimum(reach, c[:, 2] - r - h).reshape(shp)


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


@lru_cache(maxsize=2)
def _local_boxes(geo: RobotGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Each geometry's vertex box in its joint frame: centres (G, 3), half sides (G, 3)."""
    lo = np.array([v.min(axis=0) for v in geo.vertices])
    hi = np.array([v.max(axis=0) for v in geo.vertices])
    return 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + 1e-9) + 1e-12


def _times(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a (..., G, 3, 3) times v (G, 3), per geometry: (..., G, 3), the 3-term sums unrolled."""
    return a[..., 0] * v[:, None, 0] + a[..., 1] * v[:, None, 1] + a[..., 2] * v[:, None, 2]


class TierOne:
    """Tier one at K check poses, computed on demand, per geometry: one bounding ball first (all
    poses, cheap), the geometry's spheres only at the poses where the ball is not enough.

    Every value returned is a lower bound of the mesh measure it stands for (height of the
    lowest point above the table, distance to the phantom up to the ``reach`` asked, gap of a
    self-collision pair), so a rule the bound clears needs no mesh check.

    Parameters
    ----------
    poses : array, shape (K, 8, 4, 4)
    scene : Scene
    geo : RobotGeometry
    model : SphereModel
    geoms : array of geometry indices, optional
        Only these are posed (all by default); asking for another geometry's bound raises.
    """

    def __init__(self, poses: np.ndarray, scene: Scene, geo: RobotGeometry, model: SphereModel,
                 geoms: np.ndarray | None = None) -> None:
        self.poses, self.scene, self.geo, self.model = poses, scene, geo, model
        self.joints = np.asarray(geo.joints)
        ng = len(self.joints)
        sel = np.arange(ng) if geoms is None else unique_sorted(np.asarray(geoms, dtype=np.int64))
        self.posed = np.isin(np.arange(ng), sel)
        at, (bc, bh) = poses[:, self.joints[sel], :3], _local_boxes(geo)  # [K, n, 3, 4]: joint placements
        rot = at[..., :3]  # [K, n, 3, 3]
        self.ball_radii, self.hb = model.bound_radii, (height_bound(scene) if scene.has_phantom else None)
        self.refined = 0  # (pose, geometry) pairs refined to spheres, for the report
        self._box_gap = None  # [K, G], see _box_gaps
        posed = (_times(rot, model.bound_centres[sel]) + at[..., 3], _times(rot, bc[sel]) + at[..., 3],
                 _times(np.abs(rot), bh[sel]))  # [K, n, 3]: the balls, each vertex box posed (holds it)
        if len(sel) < ng:  # the other geometries NaN (never a bound)
            posed, part = tuple(np.full((len(poses), ng, 3), np.nan) for _ in posed), posed
            for f, x in zip(posed, part):
                f[:, sel] = x
        self.ball_centres, self.box_centres, self.box_halves = posed

    def subset(self, ks: np.ndarray, geoms: np.ndarray | None = None) -> "TierOne":
        """Tier one at poses ``ks`` (bounds are per pose: the same values), for ``geoms`` only."""
        return TierOne(self.poses[ks], self.scene, self.geo, self.model, geoms)

    def _need(self, gs) -> None:
        if not self.posed[np.asarray(gs, dtype=np.int64)].all():
            raise ValueError("tier one: a geometry outside the posed ones was asked for")

    def spheres(self, g: int, ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geometry g's spheres at poses ``ks`` (m,): centres (m, n_g, 3), radii (n_g,)."""
        s = slice(self.model.starts[g], self.model.starts[g] + self.model.counts[g])
        m = self.poses[ks, self.joints[g], :3]  # [m, 3, 4]
        c = (m[:, :, :3].reshape(-1, 3) @ self.model.centres[s].T).reshape(len(ks), 3, -1)
        self.refined += len(ks)
        return c.transpose(0, 2, 1) + m[:, None, :, 3], self.model.radii[s]

    def table_ball(self, g: int) -> np.ndarray:
        """Height of geometry g's bounding ball (or, where higher, its posed vertex box: exact for
        a box) above the table, shape (K,)."""
        self._need([g])
        ball = self.ball_centres[:, g, 2] - self.ball_radii[g]
        box = self.box_centres[:, g, 2] - self.box_halves[:, g, 2]
        return np.maximum(ball, box) - self.scene.table_height

    def table_spheres(self, g: int, ks: np.ndarray) -> np.ndarray:
        """Height of geometry g's lowest sphere point above the table at poses ``ks``, shape (m,)."""
        c, r = self.spheres(g, ks)
        return (c[:, :, 2] - r).min(axis=1) - self.scene.table_height

    def _box_gaps(self) -> np.ndarray:
        """Gap between each geometry's ball-and-box (the intersection of its bounding ball's box
        and its posed vertex box: both hold the geometry) and the phantom's box, (K, G), computed
        once for every geometry (the phantom rule asks each geometry twice)."""
        if self._box_gap is None:
            c, r = self.ball_centres, self.ball_radii[:, None]  # [K, G, 3], [G, 1]
            plo, phi_ = self.scene.phantom_bounds
            lo = np.maximum(c - r, self.box_centres - self.box_halves)
            hi = np.minimum(c + r, self.box_centres + self.box_halves)
            self._box_gap = max3(np.maximum(np.maximum(plo - hi, lo - phi_), 0.0))
        return self._box_gap

    def phantom_ball(self, g: int, reach: float) -> np.ndarray:
        """Distance of geometry g's bounding ball to the phantom, valid up to ``reach``, (K,)
        (+inf without a phantom): the larger of the height-field bound and the gap between the
        ball's and the phantom's boxes."""
        return self.phantom_balls(np.array([g]), np.array([reach]))[:, 0]

    def phantom_balls(self, gs: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """:meth:`phantom_ball` of geometries ``gs`` (n,), each up to its own ``reach`` (n,), in
        one pass: (K, n)."""
        gs, reach = np.asarray(gs), np.asarray(reach, dtype=float)
        self._need(gs)
        if self.hb is None:
            return np.full((len(self.poses), len(gs)), np.inf)
        out = self._box_gaps()[:, gs]  # [K, n] (a copy)
        kk, ii = np.nonzero(out < reach)  # elsewhere the box gap is the larger (the other <= reach)
        if len(kk):
            g = gs[ii]
            out[kk, ii] = np.maximum(phantom_gap(self.hb, self.ball_centres[kk, g], self.ball_radii[g], reach[ii]),
                                     out[kk, ii])
        return out

    def phantom_spheres(self, g: int, ks: np.ndarray, reach: float) -> np.ndarray:
        """The same from geometry g's spheres at poses ``ks``, shape (m,)."""
        if self.hb is None:
            return np.full(len(ks), np.inf)
        c, r = self.spheres(g, ks)
        plo, phi_ = self.scene.phantom_bounds
        lo, hi = min_rows(c - r[:, None]), max_rows(c + r[:, None])  # [m, 3] sphere-set boxes
        out = max3(np.maximum(np.maximum(plo - hi, lo - phi_), 0.0))
        near = np.flatnonzero(out < reach)  # elsewhere the box gap is the larger
        if len(near):
            out[near] = np.maximum(phantom_gap(self.hb, c[near], r[None], reach).min(axis=1), out[near])
        return out

    def phantom(self, g: int, reach: float) -> np.ndarray:
        """Geometry g's distance bound to the phantom up to ``reach`` at every pose, (K,): the
        ball's, refined to the spheres where the ball comes within ``reach``."""
        return self.phantoms(np.array([g]), np.array([reach]))[:, 0]

    def phantoms(self, gs: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """:meth:`phantom` of geometries ``gs`` (n,), each up to its own ``reach`` (n,): (K, n)."""
        out = self.phantom_balls(gs, reach)
        for i, g in enumerate(gs):
            ks = np.flatnonzero(out[:, i] < reach[i])
            if len(ks):
                out[ks, i] = self.phantom_spheres(int(g), ks, float(reach[i]))
        return out

    def self_pairs(self, margin: float) -> np.ndarray:
        """Gap of every SRDF self-collision pair, shape (K, P): the balls' gap, the spheres'
        where the balls come within ``margin``."""
        pairs = self.geo.self_pairs
        self._need(pairs.ravel())
        pa, pb = pairs[:, 0], pairs[:, 1]
        bc, br = self.ball_centres, self.ball_radii
        gap = norm3(bc[:, pa] - bc[:, pb]) - br[pa] - br[pb]  # [K, P]
        for p in np.flatnonzero((gap < margin).any(axis=0)):
            a, b = int(pa[p]), int(pb[p])
            ks = np.flatnonzero(gap[:, p] < margin)
            ca, ra = self.spheres(a, ks)
            cb, rb = self.spheres(b, ks)
            # cheap bounds first, each a lower bound of the sphere-sphere gap: each sphere set
            # against the other's bounding ball, and the gap between the sphere sets' boxes
            ga = (norm3(ca - bc[ks, b, None]) - ra).min(axis=1) - br[b]
            gb = (norm3(cb - bc[ks, a, None]) - rb).min(axis=1) - br[a]
            lo_a, hi_a = min_rows(ca - ra[:, None]), max_rows(ca + ra[:, None])
            lo_b, hi_b = min_rows(cb - rb[:, None]), max_rows(cb + rb[:, None])
            gbox = max3(np.maximum(lo_a - hi_b, lo_b - hi_a))
            gap[ks, p] = np.maximum(np.maximum(ga, gb), gbox)
            near = np.flatnonzero(gap[ks, p] < margin)
            if len(near):
                ca, cb = ca[near], cb[near]
                d = norm3(ca[:, :, None] - cb[:, None]) - ra[None, :, None] - rb[None, None, :]
                gap[ks[near], p] = d.reshape(len(near), -1).min(axis=1)
        return gap


class FullBounds:
    """Bounds given as arrays (:class:`SphereBounds`) behind :class:`TierOne`'s interface: how
    stage 3 runs the previous box filter (the benchmark's reference)."""

    def __init__(self, bounds: SphereBounds) -> None:
        self.bounds, self.refined = bounds, 0

    def subset(self, ks: np.ndarray, geoms: np.ndarray | None = None) -> "FullBounds":
        return FullBounds(SphereBounds(*(x[ks] for x in (self.bounds.table, self.bounds.phantom,
                                                          self.bounds.self_pairs)), self.bounds.reach))

    def table_ball(self, g: int) -> np.ndarray:
        return self.bounds.table[:, g].copy()

    def table_spheres(self, g: int, ks: np.ndarray) -> np.ndarray:
        return self.bounds.table[ks, g]

    def phantom_ball(self, g: int, reach: float) -> np.ndarray:
        return self.bounds.phantom[:, g].copy()

    def phantom_spheres(self, g: int, ks: np.ndarray, reach: float) -> np.ndarray:
        return self.bounds.phantom[ks, g]

    def phantom(self, g: int, reach: float) -> np.ndarray:
        return self.bounds.phantom[:, g].copy()

    def phantom_balls(self, gs: np.ndarray, reach: np.ndarray) -> np.ndarray:
        return self.bounds.phantom[:, gs]

    def phantoms(self, gs: np.ndarray, reach: np.ndarray) -> np.ndarray:
        return self.bounds.phantom[:, gs]

    def self_pairs(self, margin: float) -> np.ndarray:
        return self.bounds.self_pairs


def sphere_bounds(poses: np.ndarray, scene: Scene, geo: RobotGeometry, model: SphereModel,
                  near_table: np.ndarray, near_phantom: np.ndarray, reach: float) -> SphereBounds:
    """Tier one for all check poses at once, as arrays (:class:`TierOne` evaluated everywhere).

    Parameters
    ----------
    poses : array, shape (K, 8, 4, 4)
    near_table, near_phantom : arrays, shape (G,)
        Thresholds under which a geometry's bounding ball is refined to its spheres (the rule's
        limit plus the margin): above them the one-ball bound already proves the rule.
    reach : float
        Phantom distances are bounded up to this (>= every phantom threshold).
    """
    tier = TierOne(poses, scene, geo, model)
    k_n, ng = len(poses), len(geo.names)
    table = np.empty((k_n, ng))
    phantom = np.full((k_n, ng), np.inf)
    for g in range(ng):
        table[:, g] = tier.table_ball(g)
        ks = np.flatnonzero(table[:, g] < near_table[g])
        if len(ks):
            table[ks, g] = tier.table_spheres(g, ks)
        if scene.has_phantom:
            phantom[:, g] = tier.phantom_ball(g, reach)
            ks = np.flatnonzero(phantom[:, g] < near_phantom[g])
            if len(ks):
                phantom[ks, g] = tier.phantom_spheres(g, ks, reach)
    return SphereBounds(table=table, phantom=phantom, self_pairs=tier.self_pairs(SPHERE_MARGIN), reach=float(reach))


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
        phantom = max3(np.maximum(np.maximum(plo - hi, lo - phi_), 0.0))
    pa, pb = geo.self_pairs[:, 0], geo.self_pairs[:, 1]
    overlap = np.all((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] <= hi[:, pa]), axis=2)
    return SphereBounds(table=table, phantom=phantom, self_pairs=np.where(overlap, -1.0, 1.0), reach=np.inf)

