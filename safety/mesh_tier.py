"""Stage 3's tier two: the robot's meshes, posed exactly, and their python-fcl objects.

Where tier one (:mod:`deepmp_edge.safety.sphere_tier`) is not sure, stage 3
(:mod:`deepmp_edge.safety.collision`) decides with the true geometry from here:

- vertices posed by their joint placements (the lowest point of a polyhedron is a vertex, so
  :func:`_lowest` is the exact height above the table),
- fcl objects of every geometry, plain and inflated by its phantom clearance (vertices pushed
  out along their normals, boxes grown), built once and cached,
- the phantom mesh as an fcl BVH (cached per scene), and placement, ``collide`` and
  ``distance`` wrappers,
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.scene import Scene

__all__ = ["posed_vertices"]


def posed_vertices(geo: RobotGeometry, poses: np.ndarray) -> np.ndarray:
    """World vertices of all geometries, shape (K, sum n_g, 3), geometries in order."""
    parts = []
    for j, v in _vertices_by_joint(geo):
        m = poses[:, j]  # [K, 4, 4]
        w = np.matmul(m[None, :, :3, :3], v[:, None, :, None])[..., 0]  # [n_j, K, 3]
        parts.append(w + m[None, :, :3, 3])  # [n_j, K, 3]
    return np.concatenate(parts, axis=0).transpose(1, 0, 2)  # [K, Nv, 3] (a view)


def _transform(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) placed by M transforms (M, 4, 4): (M, n, 3), one (3M x 3) x (3 x n) product."""
    w = (m[:, :3, :3].reshape(-1, 3) @ np.asarray(points).T).reshape(len(m), 3, -1)
    return w.transpose(0, 2, 1) + m[:, None, :3, 3]


def _posed(geo: RobotGeometry, g: int, poses: np.ndarray) -> np.ndarray:
    """World vertices of geometry g at poses (M, 8, 4, 4): (M, n_g, 3)."""
    return _transform(poses[:, geo.joints[g]], geo.vertices[g])


def _lowest(geo: RobotGeometry, g: int, poses: np.ndarray) -> np.ndarray:
    """Exact lowest z of geometry g at poses (M, 8, 4, 4): (M,) (a polyhedron's lowest point is a vertex)."""
    m = poses[:, geo.joints[g]]
    return (m[:, 2, :3] @ np.asarray(geo.vertices[g]).T).min(axis=1) + m[:, 2, 3]


@lru_cache(maxsize=2)
def _vertices_by_joint(geo: RobotGeometry) -> tuple:
    """(joint, stacked vertices) in geometry order; geometries are sorted by joint."""
    if np.any(np.diff(geo.joints) < 0):
        raise RuntimeError("robot geometry is not ordered by parent joint")
    return tuple((int(j), np.concatenate([geo.vertices[g] for g in np.flatnonzero(geo.joints == j)]))
                 for j in np.unique(geo.joints))



def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Outward unit vertex normals scaled by 1 / min cos to the adjacent faces (capped at 3)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(nn > 1e-15, n / np.maximum(nn, 1e-15), 0.0)
    centre = v.mean(axis=0)
    flip = np.einsum("ij,ij->i", (a + b + c) / 3 - centre, n) < 0
    n[flip] *= -1
    vn = np.zeros_like(v)
    np.add.at(vn, f.ravel(), np.repeat(n, 3, axis=0))
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-15)
    cos = np.ones(len(v))
    dots = np.einsum("ij,ij->i", vn[f.ravel()], np.repeat(n, 3, axis=0))
    np.minimum.at(cos, f.ravel(), np.where(np.linalg.norm(np.repeat(n, 3, axis=0), axis=1) > 0, dots, 1.0))
    return vn / np.clip(cos, 1.0 / 3.0, 1.0)[:, None]


def _bvh(v: np.ndarray, f: np.ndarray):
    import fcl

    m = fcl.BVHModel()
    m.beginModel(len(v), len(f))
    m.addSubModel(np.ascontiguousarray(v, dtype=float), np.ascontiguousarray(f, dtype=np.int64))
    m.endModel()
    return m


#: The local pose of a mesh geometry (its vertices are in the joint frame): read-only, shared.
_EYE = np.eye(4)
_EYE.setflags(write=False)


class _FclCopies:
    """fcl objects of every geometry inflated by ``inflate`` per group (plain: all 0), as a
    sequence of (CollisionObject, local (4, 4)) indexed by geometry, each built on its first
    use and kept: a reach uses a few of the 27 inflated copies (a mesh's BVH costs ~2 ms to
    build), so building all of them up front was most of a cold plan's stage 3. The objects are
    those :func:`_fcl_robot` always built (same arrays, same calls), only later."""

    def __init__(self, geo: RobotGeometry, inflate: dict[str, float] | None) -> None:
        self._geo, self._inflate = geo, inflate
        self._built: list = [None] * len(geo.names)

    def __len__(self) -> int:
        return len(self._built)

    def local(self, g: int) -> np.ndarray:
        """Geometry g's local pose (its box's placement, or the identity for a mesh) without building it."""
        return self._geo.box_poses[g] if self._geo.boxes[g] is not None else _EYE

    def __getitem__(self, g: int) -> tuple:
        obj = self._built[g]
        if obj is None:
            obj = self._built[g] = self._build(int(g))
        return obj

    def __iter__(self):
        return (self[g] for g in range(len(self)))

    def _build(self, g: int) -> tuple:
        import fcl

        geo = self._geo
        c = 0.0 if self._inflate is None else self._inflate.get(geo.groups[g], 0.0)
        if geo.boxes[g] is not None:
            half = geo.boxes[g] if self._inflate is None else geo.boxes[g] + c
            return fcl.CollisionObject(fcl.Box(*(2 * half))), geo.box_poses[g]
        v, f = geo.vertices[g], geo.faces[g]
        return fcl.CollisionObject(_bvh(v if self._inflate is None else v + c * _vertex_normals(v, f), f)), _EYE


@lru_cache(maxsize=8)
def _fcl_robot(inflate_arm: float, inflate_tool: float) -> tuple[_FclCopies, _FclCopies]:
    """fcl objects of every geometry: (plain, inflated), each a sequence of (CollisionObject,
    local (4,4)) built on first use (:class:`_FclCopies`)."""
    geo = robot_geometry()
    return _FclCopies(geo, None), _FclCopies(geo, {"base": inflate_arm, "arm": inflate_arm, "tool": inflate_tool})


@lru_cache(maxsize=4)
def _fcl_phantom(scene: Scene):
    import fcl

    return fcl.CollisionObject(_bvh(scene.phantom_vertices, scene.phantom_faces))


def _placement(obj_local, pose: np.ndarray):
    """The fcl transform of an (object, local) pair at joint pose (4, 4): built once, it places
    every copy of the geometry (plain and inflated copies share their local pose)."""
    import fcl

    local = obj_local[1]
    m = pose if local is _EYE else pose @ local
    return fcl.Transform(m[:3, :3], m[:3, 3])


def _put(obj_local, transform) -> object:
    """The object of an (object, local) pair placed by a transform from :func:`_placement`."""
    obj = obj_local[0]
    obj.setTransform(transform)
    return obj


def _place(obj_local, pose: np.ndarray) -> object:
    return _put(obj_local, _placement(obj_local, pose))


#: The collision request (configuration only: fcl does not change it), shared by every call.
_REQUEST: list = []


def _collide(a, b) -> bool:
    import fcl

    if not _REQUEST:
        _REQUEST.append(fcl.CollisionRequest())
    return fcl.collide(a, b, _REQUEST[0], fcl.CollisionResult()) > 0


def _distance(a, b) -> float:
    import fcl

    return float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))

