"""Stage 6's collision model: the Panda's coal GeometryModel with the table, the phantom, the
tactile patch and a lifted copy of the tactile finger, every pair with its clearance as coal's
security margin, and a conservative broadphase of its own.

The broadphase (one ball per geometry object around its local bounding box, the table as the
half-space below its top, the phantom as its axis-aligned box) drops, per sample, only the pairs
whose ball bound exceeds the pair's security margin by 1 mm; coal decides every other pair, as
``computeCollisions`` would (a test compares them).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.core.robot import load_panda

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.robot_geometry import norm3, robot_geometry
from deepmp_edge.safety.scene import Scene

__all__ = ["collision_model", "broadphase", "phantom_bvh"]


@lru_cache(maxsize=4)
def phantom_bvh(scene: Scene):
    """coal's bounding-volume tree (OBBRSS) of the scene's phantom mesh, built once per scene: the
    mesh stage 6 checks against, and the planner's patch-depth test (:mod:`deepmp_edge.planning.patch`)."""
    import coal

    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(scene.phantom_faces), len(scene.phantom_vertices))
    bvh.addVertices(np.ascontiguousarray(scene.phantom_vertices, dtype=float))
    bvh.addTriangles(np.ascontiguousarray(scene.phantom_faces, dtype=np.int64))
    bvh.endModel()
    return bvh


@lru_cache(maxsize=4)
def _geometry(scene: Scene, config: SafetyConfig):
    """GeometryModel with table, phantom, tactile patch (and a lifted copy of the tactile finger)."""
    import coal
    import pinocchio as pin

    panda = load_panda()
    geo = robot_geometry()
    gm = panda.collision.copy()
    gm.removeAllCollisionPairs()  # the copy carries the SRDF's pairs: ours below must index from 0
    robot_ids = list(range(len(gm.geometryObjects)))
    patch_pose = pin.SE3(geo.box_poses[-1][:3, :3], geo.box_poses[-1][:3, 3])
    patch = gm.addGeometryObject(pin.GeometryObject("tactile_patch", 7, patch_pose, coal.Box(*(2 * geo.boxes[-1]))))
    robot_ids.append(patch)
    table = gm.addGeometryObject(
        pin.GeometryObject("table", 0, pin.SE3(np.eye(3), np.array([0.0, 0.0, scene.table_height - 0.5])),
                           coal.Box(6.0, 6.0, 1.0)))
    pairs: list[tuple[int, int, float, str]] = []
    slack = config.check_step
    for g in robot_ids:
        group = geo.groups[g]
        if group != "base":
            c = config.clearance_table if group == "arm" else config.clearance_table_tool
            pairs.append((g, table, max(c - slack, 0.0), "table"))
    phantom = None
    lifted = []
    if scene.has_phantom:
        phantom = gm.addGeometryObject(pin.GeometryObject("phantom", 0, pin.SE3.Identity(), phantom_bvh(scene)))
        for g in robot_ids:
            group = geo.groups[g]
            if group in ("base", "arm"):
                pairs.append((g, phantom, max(config.clearance_phantom - slack, 0.0), "phantom"))
            elif group == "tool":
                pairs.append((g, phantom, max(config.clearance_phantom_tool - slack, 0.0), "phantom"))
        # the tactile finger lifted by the indentation limit: touching the phantom = too deep
        for g in robot_ids:
            if geo.groups[g] == "tactile":
                o = gm.geometryObjects[g]
                m = o.placement.copy()
                lifted.append(gm.addGeometryObject(pin.GeometryObject(o.name + "_lifted", 7, m, o.geometry.clone())))
    for cp in panda.collision.collisionPairs:
        pairs.append((int(cp.first), int(cp.second), 0.0, "self"))
    left0 = [g for g in robot_ids if gm.geometryObjects[g].name == "panda_leftfinger_0"][0]
    for cp in panda.collision.collisionPairs:
        if int(cp.second) == left0:
            pairs.append((int(cp.first), patch, 0.0, "self"))
    tactile_pairs = [(g, phantom) for g in robot_ids if geo.groups[g] == "tactile"] if phantom is not None else []
    for a, b, _, _ in pairs:
        gm.addCollisionPair(pin.CollisionPair(a, b))
    n_main = len(pairs)
    for a, b in tactile_pairs:
        gm.addCollisionPair(pin.CollisionPair(a, b))
    for g in lifted:
        gm.addCollisionPair(pin.CollisionPair(g, phantom))
    return gm, pairs, n_main, len(tactile_pairs), lifted, phantom


def _local_box(o) -> tuple[np.ndarray, np.ndarray]:
    """The local bounding box (lo, hi) of a geometry object's shape, in the shape's own frame."""
    import coal

    geom = o.geometry
    if isinstance(geom, coal.Box):
        return -np.asarray(geom.halfSide), np.asarray(geom.halfSide)
    geom.computeLocalAABB()
    return np.asarray(geom.aabb_local.min_), np.asarray(geom.aabb_local.max_)


#: Each robot object's ball and oriented box, by (name, placement, shape kind): the robot's and
#: the tactile patch's objects are the same in every scene's model (its lifted copies are clones
#: of the tactile meshes), so their local boxes are read once per process, not once per scene.
_OBJECT_BOUNDS: dict = {}


def _object_bounds(o) -> tuple:
    """(ball centre (3,), ball radius, box centre (3,), box rotation (3, 3), box half sides (3,))
    of a robot geometry object in its parent joint's frame (read-only arrays)."""
    m = np.asarray(o.placement.homogeneous)
    key = (o.name, m.tobytes(), type(o.geometry).__name__)
    got = _OBJECT_BOUNDS.get(key)
    if got is None:
        lo, hi = _local_box(o)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pts = corners @ m[:3, :3].T + m[:3, 3]  # the object's local box in its joint frame
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        radius = np.linalg.norm(pts - centre, axis=1).max() * (1 + 1e-9) + 1e-9
        got = (centre, radius, m[:3, :3] @ (0.5 * (lo + hi)) + m[:3, 3], m[:3, :3].copy(), 0.5 * (hi - lo) * (1 + 1e-9) + 1e-9)
        for a in got:
            if isinstance(a, np.ndarray):
                a.setflags(write=False)
        _OBJECT_BOUNDS[key] = got
    return got


@lru_cache(maxsize=4)
def _balls(gm) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One ball per geometry object of ``gm`` in its parent joint's frame: centres (G, 3), radii
    (G,), parent joints (G,), kind (G,: 0 ball, 1 table box, 2 phantom mesh)."""
    n = len(gm.geometryObjects)
    centres, radii = np.zeros((n, 3)), np.zeros(n)
    joints, kind = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    for g, o in enumerate(gm.geometryObjects):
        joints[g] = o.parentJoint
        if o.name == "table":
            kind[g] = 1
            continue
        if o.name == "phantom":
            kind[g] = 2
            continue
        centres[g], radii[g] = _object_bounds(o)[:2]
    return centres, radii, joints, kind


@lru_cache(maxsize=4)
def _boxes(gm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each robot object's own bounding box in its parent joint's frame (an oriented box):
    centres (G, 3), rotations (G, 3, 3), half sides (G, 3); zero-size for the table and phantom."""
    n = len(gm.geometryObjects)
    centres, rots, halves = np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    for g, o in enumerate(gm.geometryObjects):
        if o.name in ("table", "phantom"):
            continue
        centres[g], rots[g], halves[g] = _object_bounds(o)[2:]
    return centres, rots, halves


@lru_cache(maxsize=4)
def _pair_kinds(gm) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``gm``'s collision pairs by kind, each robot object first: robot x robot (n, 3: a, b,
    pair), robot x table (n, 2: a, pair), robot x phantom (n, 2: a, pair), and the pairs of two
    non-robot objects (no bound, always kept)."""
    kind = _balls(gm)[3]
    rr, table, ph, none = [], [], [], []
    for p, cp in enumerate(gm.collisionPairs):
        a, b = int(cp.first), int(cp.second)
        ka, kb = kind[a], kind[b]
        if ka and kb:
            none.append(p)
            continue
        if ka:
            a, b, ka, kb = b, a, kb, ka
        if kb == 0:
            rr.append((a, b, p))
        elif kb == 1:
            table.append((a, p))
        else:
            ph.append((a, p))
    out = (np.array(rr, dtype=np.int64).reshape(-1, 3), np.array(table, dtype=np.int64).reshape(-1, 2),
           np.array(ph, dtype=np.int64).reshape(-1, 2), np.array(none, dtype=np.int64))
    for x in out:
        x.setflags(write=False)
    return out


def _broadphase(gm, scene: Scene, oMi: np.ndarray, lift: np.ndarray, lifted: list, margins: np.ndarray) -> np.ndarray:
    """Pairs that may be closer than their security margin, shape (S, P) bool.

    One ball per robot object (around its local bounding box) and the box itself (oriented),
    the table as the half-space below its top, the phantom as its axis-aligned box; a pair is
    dropped only where a lower bound of its distance exceeds its margin by 1 mm: the larger of
    the balls' and the boxes' (the gap between the two boxes' projections on each box's three
    axes, separating-axis style; the box's lowest point above the table; the gap between the
    box's world-axis extent and the phantom's box).

    The balls are posed at every sample, the boxes only at the (sample, pair) entries whose ball
    bound does not drop the pair (the larger of the two bounds drops it where the ball's does):
    the same kept pairs as posing every box at every sample, for a third of the arithmetic.
    """
    centres, radii, joints, kind = _balls(gm)
    bc, brot, bh = _boxes(gm)
    s_n = len(oMi)
    m = oMi[:, joints]  # [S, G, 4, 4]
    r, t = m[:, :, :3, :3], m[:, :, :3, 3]
    c = _times(r, centres) + t  # [S, G, 3]
    is_lifted = np.zeros(len(joints), dtype=bool)
    if lifted:
        c[:, lifted] += lift[:, None]
        is_lifted[lifted] = True

    def boxes(s: np.ndarray, g: np.ndarray, axes: bool = True):
        """Box centres (n, 3), axes (n, 3, 3: columns) and world half extents (n, 3) of objects
        g (n,) at samples s (n,): the same products and sums as posing them all."""
        rs = r[s, g]  # [n, 3, 3]
        oc = _times(rs, bc[g]) + t[s, g]
        up = is_lifted[g]
        if up.any():
            oc[up] += lift[s[up]]
        rot = np.stack([_times(rs, brot[g, :, k]) for k in range(3)], axis=2)
        return oc, rot, _times(np.abs(rot), bh[g])

    rr, table, ph, none = _pair_kinds(gm)
    lb = np.empty((s_n, len(gm.collisionPairs)))
    lb[:, none] = -np.inf
    if len(rr):  # robot x robot: the balls everywhere, the oriented boxes where the balls are near
        a, b, p = rr[:, 0], rr[:, 1], rr[:, 2]
        lb[:, p] = norm3(c[:, a] - c[:, b]) - radii[a] - radii[b]
        s, i = np.nonzero(lb[:, p] <= margins[p] + 1e-3)
        if len(s):
            a, b = a[i], b[i]
            oca, ra_, _ = boxes(s, a)
            ocb, rb_, _ = boxes(s, b)
            axes = np.concatenate([ra_, rb_], axis=2)  # [n, 3, 6] unit axes
            d = np.abs(np.einsum("sc,sck->sk", oca - ocb, axes))
            pa = np.einsum("skl,sl->sk", np.abs(np.einsum("sck,scl->skl", axes, ra_)), bh[a])
            pb = np.einsum("skl,sl->sk", np.abs(np.einsum("sck,scl->skl", axes, rb_)), bh[b])
            lb[s, p[i]] = np.maximum(lb[s, p[i]], (d - pa - pb).max(axis=1))
    if len(table):  # robot x table: the lowest point of the ball or of the box
        a, p = table[:, 0], table[:, 1]
        ball = c[:, a, 2] - radii[a]  # [S, n]
        s, i = np.nonzero(ball - scene.table_height <= margins[p] + 1e-3)
        if len(s):
            oc, _, extent = boxes(s, a[i])
            ball[s, i] = np.maximum(ball[s, i], oc[:, 2] - extent[:, 2])
        lb[:, p] = ball - scene.table_height
    if len(ph):  # robot x phantom: the ball's and the box's gap to the phantom's box
        a, p = ph[:, 0], ph[:, 1]
        lo, hi = scene.phantom_bounds
        ca = c[:, a]
        ball = norm3(np.maximum(np.maximum(lo - ca, ca - hi), 0.0)) - radii[a]
        s, i = np.nonzero(ball <= margins[p] + 1e-3)
        if len(s):
            oc, _, extent = boxes(s, a[i])
            gap = np.maximum(np.maximum(lo - (oc + extent), (oc - extent) - hi), 0.0)
            ball[s, i] = np.maximum(ball[s, i], norm3(gap))
        lb[:, p] = ball
    return lb <= margins[None] + 1e-3


def _times(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a (..., G, 3, 3) @ v (G, 3) per object, shape (..., G, 3), unrolled (three products and
    two sums in a fixed order: the same values for one entry or for all)."""
    return a[..., 0] * v[..., None, 0] + a[..., 1] * v[..., None, 1] + a[..., 2] * v[..., None, 2]


#: Public names of the two entry points.
collision_model = _geometry
broadphase = _broadphase
