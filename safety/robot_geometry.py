"""The Panda's collision geometry as plain arrays, grouped by the rules that apply to it.

Each geometry object of ``load_panda().collision`` (STL meshes read from their ``meshPath`` by a
tiny binary-STL reader, boxes as their 8 corners) keeps its parent joint and its vertices in that
joint's frame. One box is added: the tactile patch and its mount on the left finger, whose outer
face holds the contact point :data:`deepmp_edge.core.robot.CONTACT_FRAME`.

Groups (the rule each one follows):

``base``
    ``panda_link0``: fixed on the table (exempt from the table clearance).
``arm``
    ``panda_link1`` .. ``panda_link7``: table and phantom clearance.
``tool``
    hand and right finger: the tool clearances (smaller, they sit beside the contact point).
``tactile``
    left finger and tactile patch: may touch the phantom, within the indentation rules.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from deepmp_edge.core.robot import TACTILE_OFFSET, load_panda

__all__ = ["RobotGeometry", "robot_geometry", "read_stl", "box_mesh", "joint_poses", "contact_points", "norm3", "max3", "min_rows", "max_rows", "PATCH_CENTRE", "PATCH_HALF"]

#: Tactile patch box in the ``panda_leftfinger`` frame: centre and half sides, metres. Its +z face
#: is at the contact point's z, so the contact point lies on the patch surface.
PATCH_HALF = np.array([0.010, 0.012, 0.011])
PATCH_CENTRE = np.array([TACTILE_OFFSET[0], 0.012, TACTILE_OFFSET[2] - PATCH_HALF[2]])


def norm3(d: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (of length 3), shape d.shape[:-1]: np.linalg.norm's
    sum of squares written out (the same sum in the same order; numpy's reduction over a
    length-3 axis costs several times the arithmetic)."""
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def max3(d: np.ndarray) -> np.ndarray:
    """Maximum over the last axis (of length 3), shape d.shape[:-1]: the same values as
    ``d.max(axis=-1)`` (NaN propagates alike), written out (a reduction over a length-3 axis
    costs some 30 times the two elementwise maxima)."""
    return np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])


def _rows(a: np.ndarray, op) -> np.ndarray:
    """``op`` (np.minimum or np.maximum) reduced over axis 1 of a (m, n, c), shape (m, c)."""
    if a.shape[1] <= 12:  # a few elementwise passes over (m, c)
        out = a[:, 0].copy()
        for i in range(1, a.shape[1]):
            op(out, a[:, i], out=out)
        return out
    out = np.empty((a.shape[0], a.shape[2]))
    for k in range(a.shape[2]):  # one column at a time: a reduction over a contiguous-ish row
        op.reduce(a[..., k], axis=1, out=out[:, k])
    return out


def min_rows(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=1)`` for a (m, n, c) with n >= 1, the same values (min and max are exact in
    any order), several times cheaper: numpy's reduction over a middle axis of short rows is
    slow."""
    return _rows(a, np.minimum)


def max_rows(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=1)`` for a (m, n, c) with n >= 1: see :func:`min_rows`."""
    return _rows(a, np.maximum)


def read_stl(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of a binary STL file, duplicate vertices merged."""
    raw = Path(path).read_bytes()
    if len(raw) < 84:
        raise ValueError(f"{path}: too short for a binary STL")
    count = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    if len(raw) != 84 + count * rec.itemsize:
        raise ValueError(f"{path}: not a binary STL of {count} triangles")
    tri = np.frombuffer(raw, dtype=rec, count=count, offset=84)["v"].astype(np.float64)  # [F, 3, 3]
    verts, inv = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    return verts, inv.reshape(-1, 3).astype(np.int64)


def box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (8, 3) and 12 outward-wound triangles of an axis-aligned box centred at 0."""
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )
    return s * np.asarray(half, dtype=float), faces


@dataclass(frozen=True, eq=False)
class RobotGeometry:
    """Collision geometry in parent-joint frames.

    Attributes
    ----------
    names : tuple of str
        Geometry names (``load_panda().collision`` order, then ``tactile_patch``).
    links : tuple of str
        Link (frame) name of each geometry.
    groups : tuple of str
        'base', 'arm', 'tool' or 'tactile'.
    joints : array of int, shape (G,)
        Parent joint (0 = the fixed base).
    vertices : list of arrays (n_g, 3)
        In the parent joint's frame.
    faces : list of arrays (f_g, 3)
    boxes : list of array (3,) or None
        Half sides when the geometry is a box (its placement is then ``box_poses[g]``).
    box_poses : list of (4, 4) arrays or None
        joint <- box for boxes.
    self_pairs : array of int, shape (P, 2)
        Pairs checked for self-collision (the SRDF's remaining ones, plus the patch).
    contact_point : array, shape (3,)
        The contact point in joint 7's frame.
    """

    names: tuple
    links: tuple
    groups: tuple
    joints: np.ndarray
    vertices: list
    faces: list
    boxes: list
    box_poses: list
    self_pairs: np.ndarray
    contact_point: np.ndarray

    def indices(self, group: str) -> np.ndarray:
        return np.array([i for i, g in enumerate(self.groups) if g == group], dtype=np.int64)


def _group(link: str) -> str:
    if link == "panda_link0":
        return "base"
    if link.startswith("panda_link"):
        return "arm"
    if link in ("panda_leftfinger", "tactile_patch"):
        return "tactile"
    return "tool"


@lru_cache(maxsize=1)
def robot_geometry() -> RobotGeometry:
    """The Panda's collision geometry (cached; arrays read-only)."""
    import coal

    panda = load_panda()
    model, gm = panda.model, panda.collision
    names, links, joints, verts, faces, boxes, box_poses = [], [], [], [], [], [], []
    for g in gm.geometryObjects:
        link = model.frames[g.parentFrame].name
        m = np.array(g.placement.homogeneous)
        if isinstance(g.geometry, coal.Box):
            half = np.array(g.geometry.halfSide, dtype=float)
            v, f = box_mesh(half)
            boxes.append(half)
            box_poses.append(m)
        else:
            v, f = read_stl(g.meshPath)
            v = v * np.asarray(g.meshScale, dtype=float)
            boxes.append(None)
            box_poses.append(None)
        names.append(g.name)
        links.append(link)
        joints.append(int(g.parentJoint))
        verts.append(v @ m[:3, :3].T + m[:3, 3])
        faces.append(f)
    finger = model.frames[model.getFrameId("panda_leftfinger")]
    f_pose = np.array(finger.placement.homogeneous)  # joint 7 <- left finger
    p_pose = f_pose.copy()
    p_pose[:3, 3] = f_pose[:3, :3] @ PATCH_CENTRE + f_pose[:3, 3]
    v, f = box_mesh(PATCH_HALF)
    names.append("tactile_patch")
    links.append("tactile_patch")
    joints.append(int(finger.parentJoint))
    verts.append(v @ p_pose[:3, :3].T + p_pose[:3, 3])
    faces.append(f)
    boxes.append(PATCH_HALF.copy())
    box_poses.append(p_pose)
    pairs = [(int(p.first), int(p.second)) for p in gm.collisionPairs]
    patch = len(names) - 1
    left0 = names.index("panda_leftfinger_0")
    pairs += [(a, patch) for a, b in pairs if b == left0]
    contact = f_pose[:3, :3] @ TACTILE_OFFSET + f_pose[:3, 3]
    for v in verts:
        v.setflags(write=False)
    return RobotGeometry(
        names=tuple(names),
        links=tuple(links),
        groups=tuple(_group(n) for n in links),
        joints=np.array(joints),
        vertices=verts,
        faces=faces,
        boxes=boxes,
        box_poses=box_poses,
        self_pairs=np.array(pairs, dtype=np.int64),
        contact_point=contact,
    )


@lru_cache(maxsize=1)
def _joint_placements() -> np.ndarray:
    """parent joint <- joint j at q = 0, shape (7, 4, 4); every Panda arm joint turns about its z."""
    model = load_panda().model
    out = np.empty((7, 4, 4))
    for j in range(1, 8):
        if model.joints[j].shortname() != "JointModelRZ" or model.parents[j] != j - 1:
            raise RuntimeError(f"joint {j}: expected a revolute z joint on joint {j - 1}, got {model.joints[j].shortname()}")
        out[j - 1] = np.array(model.jointPlacements[j].homogeneous)
    out.setflags(write=False)
    return out


def joint_poses(q: np.ndarray) -> np.ndarray:
    """base <- joint placements for all configurations at once, shape (K, 8, 4, 4) for q (K, 7).

    Index 0 is the fixed base. The same product of the URDF's placements and z rotations that
    pinocchio's ``forwardKinematics`` computes (a test compares them), batched over K in numpy:
    about a microsecond per configuration instead of a pinocchio call per configuration.
    """
    q = np.asarray(q, dtype=float)
    place = _joint_placements()
    k = len(q)
    out = np.empty((k, 8, 4, 4))
    out[:, 0] = np.eye(4)
    c, s = np.cos(q), np.sin(q)
    for j in range(7):
        m = (out[:, j].reshape(-1, 4) @ place[j]).reshape(k, 4, 4)  # one gemm for all K
        # right-multiply by Rz(q_j): columns 0 and 1 rotate, 2 and 3 stay
        out[:, j + 1, :, 0] = m[:, :, 0] * c[:, j, None] + m[:, :, 1] * s[:, j, None]
        out[:, j + 1, :, 1] = m[:, :, 1] * c[:, j, None] - m[:, :, 0] * s[:, j, None]
        out[:, j + 1, :, 2:] = m[:, :, 2:]
    return out


def contact_points(q: np.ndarray, block: int = 4096) -> np.ndarray:
    """The contact point in the base frame, shape (K, 3) m for q (K, 7): what
    ``forward_kinematics(q)[0]`` gives, from :func:`joint_poses` (joint 7's pose times
    :attr:`RobotGeometry.contact_point`) in blocks of ``block`` configurations, instead of a
    pinocchio call per configuration (a plot's or a check's 1 kHz samples)."""
    q = np.asarray(q, dtype=float).reshape(-1, 7)
    c = robot_geometry().contact_point
    out = np.empty((len(q), 3))
    for a in range(0, len(q), block):
        t = joint_poses(q[a:a + block])[:, 7]
        out[a:a + block] = t[:, :3, :3] @ c + t[:, :3, 3]
    return out
