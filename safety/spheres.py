"""Sphere model of the Panda's collision geometry: the conservative first tier of stage 3.

Every geometry of :func:`deepmp_edge.safety.robot_geometry.robot_geometry` gets a few spheres in
its parent joint's frame whose union encloses it:

Meshes
    Each triangle is split into n^2 congruent sub-triangles (n = ceil(longest edge /
    ``SUBDIVIDE_EDGE``)), the sub-triangles are clustered by their centroids (k-means, farthest-point
    start, fixed iteration count: deterministic), and each cluster gets the smallest ball we find
    around all its sub-triangles' corners. A ball is convex, so it holds every sub-triangle whose
    corners it holds: the union holds every triangle, i.e. the whole surface (and every vertex).
Boxes
    A grid of near-cubic cells, one circumscribed ball per cell: the union holds the box's volume.

Why the surface suffices. The lowest point of a solid is on its surface (table plane); a solid
whose surface lies above a height field lies above it (each vertical line enters and leaves the
solid through its surface); and the mesh checks of tier two (fcl) are triangle tests themselves.

Tier one asks, for all check poses at once (no loop in Python), lower bounds on
- the height of each sphere's lowest point above the table plane,
- its distance to the phantom: ``c_z - r - H`` with H an upper bound of every phantom triangle's
  height over the square footprint of half side ``r + reach`` around the centre (a 2-D
  range-maximum table over a 3 mm grid, built once per scene), valid up to ``reach``,
- the gap between spheres of the SRDF's self-collision pairs (``|c_a - c_b| - r_a - r_b``).
A (pose, geometry) whose bound clears the rule's limit by ``SPHERE_MARGIN`` needs no mesh check.

Spheres are built from the meshes at first use and cached (deterministic: same meshes, same
spheres).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.scene import RASTER_RES, Scene

__all__ = [
    "SPHERE_MARGIN",
    "SphereModel",
    "sphere_model",
    "mesh_spheres",
    "box_spheres",
    "subdivide",
    "posed_centres",
    "HeightBound",
    "height_bound",
    "phantom_gap",
    "self_gap",
]

#: Longest edge of the sub-triangles the spheres are fitted to, metres.
SUBDIVIDE_EDGE = 0.01
#: How far a ball may stick out of the mesh beyond its inscribed radius when choosing centres, m.
COVER_SLACK = 0.01
#: Tier one hands a (pose, geometry) to tier two when its bound is within this of the limit, m.
SPHERE_MARGIN = 0.002
#: Spacing of the interior grid the centres are drawn from, m.
INTERIOR_STEP = 0.01
_BALL_ITERS = 60


@dataclass(frozen=True, eq=False)
class SphereModel:
    """Spheres of every geometry, in parent-joint frames.

    Attributes
    ----------
    centres : array, shape (S, 3)
    radii : array, shape (S,)
    geometry : array of int, shape (S,)
        Geometry index of each sphere (spheres are grouped by geometry, in geometry order).
    joints : array of int, shape (S,)
        Parent joint of each sphere.
    starts, counts : arrays of int, shape (G,)
        Each geometry's spheres are ``starts[g] : starts[g] + counts[g]``.
    bound_centres, bound_radii : arrays, shapes (G, 3), (G,)
        One ball per geometry holding all its spheres (for culling).
    """

    centres: np.ndarray
    radii: np.ndarray
    geometry: np.ndarray
    joints: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    bound_centres: np.ndarray
    bound_radii: np.ndarray


def subdivide(v: np.ndarray, f: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into n^2 congruent ones with edges <= ``max_edge``.

    Returns
    -------
    corners : array, shape (T, 3, 3)
        The sub-triangles' corners (they tile the original triangles exactly).
    parent : array of int, shape (T,)
        Index of the original face.
    """
    tri = np.asarray(v, dtype=float)[np.asarray(f)]  # [F, 3, 3]
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    ns = np.maximum(1, np.ceil(edge / max_edge - 1e-12).astype(np.int64))
    out, parent = [], []
    for n in np.unique(ns):
        idx = np.flatnonzero(ns == n)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        up = (i + j) < n
        dn = (i + j) < n - 1
        # barycentric (along a->b, along a->c) of the corners, in units of 1/n
        ups = np.stack([np.stack([i, j], -1), np.stack([i + 1, j], -1), np.stack([i, j + 1], -1)], 2)[up]
        dns = np.stack([np.stack([i + 1, j], -1), np.stack([i + 1, j + 1], -1), np.stack([i, j + 1], -1)], 2)[dn]
        bary = np.concatenate([ups, dns]).astype(float) / n  # [n^2, 3 corners, 2]
        a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]  # [m, 3]
        pts = (a[:, None, None] + bary[None, :, :, :1] * (b - a)[:, None, None]
               + bary[None, :, :, 1:] * (c - a)[:, None, None])  # [m, n^2, 3, 3]
        out.append(pts.reshape(-1, 3, 3))
        parent.append(np.repeat(idx, len(bary)))
    order = np.argsort(np.concatenate(parent), kind="stable")
    return np.concatenate(out)[order], np.concatenate(parent)[order]


def _ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A small ball holding all ``points`` (P, 3): Badoiu-Clarkson iterations from the box centre;
    the radius is the exact largest distance from the final centre (enclosure is exact)."""
    c = 0.5 * (points.min(axis=0) + points.max(axis=0))
    for i in range(_BALL_ITERS):
        far = points[int(np.argmax(((points - c) ** 2).sum(axis=1)))]
        c = c + (far - c) / (i + 2)
    r = float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))
    return c, r * (1.0 + 1e-9) + 1e-12


def _depths(v: np.ndarray, f: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid points (P, 3) inside a (near-)convex mesh and their distance to its face planes (P,)."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    keep = np.linalg.norm(n, axis=1) > 1e-12
    n = n[keep] / np.linalg.norm(n[keep], axis=1, keepdims=True)
    a = tri[keep, 0]
    n *= np.sign(np.einsum("ij,ij->i", a - v.mean(axis=0), n) + 1e-15)[:, None]  # outward
    lo, hi = v.min(axis=0), v.max(axis=0)
    axes = [np.arange(lo[i] + 0.5 * step, hi[i], step) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    depth = (np.einsum("ij,ij->i", a, n)[None] - g @ n.T).min(axis=1)  # > 0 inside a convex mesh
    inside = depth > 0
    return g[inside], depth[inside]


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise distances (A, B) of points a (A, 3) and b (B, 3)."""
    return np.sqrt(np.maximum((a**2).sum(axis=1)[:, None] - 2 * a @ b.T + (b**2).sum(axis=1)[None], 0.0))


def mesh_spheres(v: np.ndarray, f: np.ndarray, slack: float = COVER_SLACK, max_edge: float = SUBDIVIDE_EDGE,
                 step: float = INTERIOR_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Spheres whose union holds every triangle of a mesh: centres (n, 3), radii (n,).

    Centres are interior grid points chosen greedily (set cover): a point of inscribed radius
    ``d`` covers the surface samples within ``d + slack`` of it (balls deep inside the solid
    stick out little); each sub-triangle then goes to the chosen centre it sticks out least
    from and each ball's radius is the largest distance to its sub-triangles' corners, so the
    enclosure is exact whatever the greedy choice.
    """
    corners, _ = subdivide(v, f, max_edge)  # [T, 3, 3]
    x = corners.mean(axis=1)  # [T, 3]
    cand, depth = _depths(v, f, step)
    if len(cand) == 0:
        c, r = _ball(corners.reshape(-1, 3))
        return c[None], np.array([r])
    # the cover is decided on one sample per ``step`` voxel of the surface (the radii below are
    # exact for every sub-triangle whatever the cover)
    _, first = np.unique(np.floor(x / step).astype(np.int64), axis=0, return_index=True)
    xs = x[np.sort(first)]
    excess = _dist(cand, xs) - depth[:, None]  # [C, X] how far a ball at c reaching x sticks out
    cover = excess <= slack
    gain = cover.sum(axis=1)
    uncovered = np.ones(len(xs), dtype=bool)
    chosen = []
    while uncovered.any():
        best = int(np.argmax(gain))
        if gain[best] == 0:  # a fine enough grid covers everything; else take the nearest ball
            best = int(np.argmin(np.where(uncovered[None], excess, np.inf).min(axis=1)))
            cover[best, uncovered] = True
        new = uncovered & cover[best]
        chosen.append(best)
        uncovered &= ~new
        gain -= cover[:, new].sum(axis=1)
    chosen = np.array(chosen)
    lab = chosen[np.argmin(_dist(cand[chosen], x) - depth[chosen, None], axis=0)]  # [T]
    centres, radii = [], []
    for c in np.unique(lab):
        pts = corners[lab == c].reshape(-1, 3)
        centres.append(cand[c])
        radii.append(float(np.sqrt(((pts - cand[c]) ** 2).sum(axis=1).max())) * (1.0 + 1e-9) + 1e-12)
    return np.array(centres), np.array(radii)


def box_spheres(half: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Balls circumscribing a grid of near-cubic cells of a box: centres (n, 3) in the frame
    ``pose`` (4, 4) maps the box from, radii (n,); their union holds the box's volume."""
    side = 2.0 * np.asarray(half, dtype=float)
    cell = max(side.min(), side.max() / 3.0)
    n = np.maximum(1, np.ceil(side / cell - 1e-9).astype(np.int64))
    step = side / n
    axes = [-half[a] + step[a] * (np.arange(n[a]) + 0.5) for a in range(3)]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    r = 0.5 * float(np.linalg.norm(step)) * (1.0 + 1e-9) + 1e-12
    return local @ pose[:3, :3].T + pose[:3, 3], np.full(len(local), r)


#: Bump when the construction changes (part of the disk cache key).
ALGORITHM_VERSION = 1


def _geometry_key(geo: RobotGeometry) -> str:
    """sha256 of everything the spheres depend on: meshes, boxes, parameters, algorithm version."""
    h = hashlib.sha256(f"v{ALGORITHM_VERSION} {SUBDIVIDE_EDGE} {COVER_SLACK} {INTERIOR_STEP}".encode())
    for g in range(len(geo.names)):
        h.update(geo.names[g].encode())
        h.update(np.ascontiguousarray(geo.vertices[g], dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(geo.faces[g], dtype=np.int64).tobytes())
        if geo.boxes[g] is not None:
            h.update(np.ascontiguousarray(geo.boxes[g], dtype=np.float64).tobytes())
            h.update(np.ascontiguousarray(geo.box_poses[g], dtype=np.float64).tobytes())
    return h.hexdigest()


def cache_dir() -> Path:
    """Where built sphere models are kept: ``$DEEPMP_EDGE_CACHE`` or ``~/.cache/deepmp-edge``."""
    env = os.environ.get("DEEPMP_EDGE_CACHE")
    return Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "deepmp-edge"


def encloses_vertices(model: "SphereModel", geo: RobotGeometry) -> float:
    """Largest distance by which a mesh vertex lies outside its geometry's spheres (<= 0: none)."""
    worst = -np.inf
    for g in range(len(geo.names)):
        s = slice(model.starts[g], model.starts[g] + model.counts[g])
        d = _dist(np.asarray(geo.vertices[g], dtype=float), model.centres[s]) - model.radii[s][None]
        worst = max(worst, float(d.min(axis=1).max()))
    return worst


def sphere_model(geo: RobotGeometry | None = None, use_cache: bool = True) -> SphereModel:
    """The sphere model of ``geo`` (default: the Panda's); read-only arrays.

    Read from the packaged :data:`PACKAGED` file or :func:`cache_dir` when one was built from
    exactly these inputs (sha256 of meshes, boxes and parameters) and every mesh vertex lies
    inside its spheres (checked at load); otherwise built from the meshes (a few seconds) and
    written to :func:`cache_dir`. Kept in memory after the first call.
    """
    geo = robot_geometry() if geo is None else geo
    return _sphere_model(geo, use_cache)


#: The Panda's sphere model as built by this module, shipped with the package (a test rebuilds
#: it from the meshes and compares), so a first plan on a fresh machine does not build it.
PACKAGED = Path(__file__).with_name("spheres_panda.npz")


def _load(path: Path, key: str, geo: RobotGeometry) -> SphereModel | None:
    """A stored model if it is for exactly these inputs and holds every mesh vertex, else None."""
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = str(z["key"])
            model = _finish(z["centres"], z["radii"], z["geometry"], np.asarray(geo.joints))
    except (OSError, ValueError, KeyError):
        return None
    return model if stored == key and encloses_vertices(model, geo) <= 0.0 else None


def save(model: SphereModel, geo: RobotGeometry, path: Path) -> Path:
    """Write ``model`` with the key of ``geo`` (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, centres=model.centres, radii=model.radii, geometry=model.geometry, key=np.array(_geometry_key(geo)))
    os.replace(tmp, path)
    return path


@lru_cache(maxsize=4)
def _sphere_model(geo: RobotGeometry, use_cache: bool) -> SphereModel:
    key = _geometry_key(geo)
    path = cache_dir() / f"spheres-{key[:24]}.npz"
    if use_cache:
        for candidate in (PACKAGED, path):
            if candidate.is_file() and (model := _load(candidate, key, geo)) is not None:
                return model
    model = _build(geo)
    if use_cache:
        try:
            save(model, geo, path)
        except OSError:
            pass  # a read-only home: keep the model in memory only
    return model


def _build(geo: RobotGeometry) -> SphereModel:
    cs, rs, gs = [], [], []
    for g in range(len(geo.names)):
        if geo.boxes[g] is not None:
            c, r = box_spheres(geo.boxes[g], geo.box_poses[g])
        else:
            c, r = mesh_spheres(geo.vertices[g], geo.faces[g])
        cs.append(c)
        rs.append(r)
        gs.append(np.full(len(r), g))
    return _finish(np.concatenate(cs), np.concatenate(rs), np.concatenate(gs), np.asarray(geo.joints))


def _finish(centres: np.ndarray, radii: np.ndarray, geometry: np.ndarray, joints_of: np.ndarray) -> SphereModel:
    n_geo = len(joints_of)
    centres, radii, geometry = np.array(centres, dtype=float), np.array(radii, dtype=float), np.array(geometry, dtype=np.int64)
    if np.any(np.diff(geometry) < 0) or set(np.unique(geometry)) != set(range(n_geo)):
        raise ValueError("sphere model: spheres must be grouped by geometry, every geometry present")
    counts = np.bincount(geometry, minlength=n_geo)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    bc, br = [], []
    for g in range(n_geo):
        c, r = centres[geometry == g], radii[geometry == g]
        b = 0.5 * ((c - r[:, None]).min(axis=0) + (c + r[:, None]).max(axis=0))
        bc.append(b)
        br.append(float((np.linalg.norm(c - b, axis=1) + r).max()) * (1.0 + 1e-9))
    model = SphereModel(centres=centres, radii=radii, geometry=geometry, joints=joints_of[geometry],
                        starts=starts, counts=counts, bound_centres=np.array(bc), bound_radii=np.array(br))
    for a in (model.centres, model.radii, model.geometry, model.joints, model.starts, model.counts,
              model.bound_centres, model.bound_radii):
        a.setflags(write=False)
    return model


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
