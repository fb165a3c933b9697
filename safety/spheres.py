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

Tier one (:mod:`deepmp_edge.safety.sphere_tier`) bounds, from these spheres, each geometry's
height above the table, its distance to the phantom and the self-collision gaps; a (pose,
geometry) whose bound clears the rule's limit by ``SPHERE_MARGIN`` needs no mesh check.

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

from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry

__all__ = [
    "SPHERE_MARGIN",
    "SphereModel",
    "sphere_model",
    "mesh_spheres",
    "box_spheres",
    "subdivide",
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
    if np.any(np.diff(geometry) < 0) or set(unique_sorted(geometry)) != set(range(n_geo)):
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
