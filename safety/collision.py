"""Stage 3: collision and contact check of the ProMP curve, in two tiers (spheres, then python-fcl).

Check poses
    Every trajectory sample, plus intermediate phases so that no point of any link moves more
    than ``check_step`` between two checks (``check_step / 5`` where the tactile finger is within
    ``approach_distance`` of the phantom). The bound for the segment between two samples is
    sum_j TV_j * R_j, with TV_j the joint's total variation over the segment (on a 4x finer phase
    grid) and R_j the largest distance from joint j's origin to any vertex of the links it moves
    (measured at both ends, plus the step as slack). Between two checks the clearances below
    hold up to that step. All check poses are posed in one batched forward-kinematics pass.

Tier one (:mod:`deepmp_edge.safety.spheres`, all poses at once)
    Every geometry is enclosed by spheres; lower bounds on its height above the table, its
    distance to the phantom (a conservative height-field bound) and the gap to the other link
    of each self-collision pair are computed for every check pose in one vectorised pass (one
    bounding ball per geometry first, its spheres only where that ball comes near). A (pose,
    geometry) whose bound clears the rule by ``SPHERE_MARGIN`` is proven clear: tier two never
    sees it. Tier one only ever skips work; it never refuses and never accepts on its own where
    a sphere comes within the margin (a test draws poses near the table and the dome and checks
    that tier one never clears what the mesh check refuses).

Tier two: the meshes, where tier one is not sure
    Table: the lowest point of a polyhedron is a vertex, so the height of each link above the
        table is computed exactly from its posed vertices (meshes and box corners) wherever a
        sphere bound comes within the clearance, and at the poses needed to report the exact
        minimum. ``panda_link0`` is exempt.
    Phantom: links whose spheres come within their clearance are collided (fcl ``collide``) as
        copies inflated by the clearance (vertices pushed out along their normals, boxes grown);
        each flagged pose is confirmed with an fcl ``distance`` query on the true geometry, and any
        vertex below the phantom surface (a link inside the phantom, which a surface mesh cannot
        report) fails at once.
    The tactile finger (left finger and patch) may touch: no point of it may be deeper than
        ``indentation_limit`` below the surface; for RTP it may not touch at all before the final
        ``rtp_contact_window`` of the phase; for WPP the contact point must stay within
        [-``wpp_max_lift``, ``indentation_limit``] of the surface along the whole path.
    Self-collision: the SRDF's remaining pairs whose spheres overlap, fcl ``collide``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import Check, CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.robot_geometry import joint_poses as _batched_joint_poses
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.spheres import (
    SPHERE_MARGIN,
    SphereModel,
    height_bound,
    phantom_gap,
    posed_centres,
    self_gap,
    sphere_model,
)

__all__ = ["CollisionResult", "CollisionStage", "StageOutcome", "SphereBounds", "box_bounds", "check_collisions", "joint_poses", "posed_vertices", "sphere_bounds"]

#: Subdivision of each trajectory segment used to measure joint total variation.
FINE = 4
#: Check step near the phantom, as a fraction of ``check_step``.
CONTACT_STEP_FRACTION = 0.2
#: Links whose spheres come nearer than this get an fcl distance for the report.
REPORT_DISTANCE_RANGE = 0.05
#: Poses per link at which the report's phantom distance is measured with fcl (the nearest by
#: tier one's bound), besides those tier two checks anyway.
REPORT_DISTANCE_POSES = 1


@dataclass(frozen=True)
class CollisionResult:
    """Check poses and what the later stages need from them.

    Attributes
    ----------
    phases : array, shape (K,)
        Phases of the check poses, sorted, 0 and 1 included.
    contact_gap : array, shape (K,)
        Vertical gap of the tactile finger's lowest point above the phantom surface, metres
        (negative = pressing in).
    n_checks : int
    q : array, shape (K, 7), optional
        Joint positions at the check poses.
    poses : array, shape (K, 8, 4, 4), optional
        base <- joint placements at the check poses (the one forward-kinematics pass of stage 3,
        reused by the later stages where their grid is a subset).
    tier_two : dict, optional
        How many (pose, geometry) and (pose, pair) checks tier one handed to the meshes.
    """

    phases: np.ndarray
    contact_gap: np.ndarray
    n_checks: int
    q: np.ndarray | None = None
    poses: np.ndarray | None = None
    tier_two: dict | None = None


def joint_poses(q: np.ndarray) -> np.ndarray:
    """base <- joint placements, shape (K, 8, 4, 4) for q (K, 7); index 0 is the fixed base."""
    return _batched_joint_poses(q)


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


@lru_cache(maxsize=2)
def _spheres(geo: RobotGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Bounding sphere of each geometry in its joint frame: centres (G, 3), radii (G,)."""
    c = np.array([0.5 * (v.min(axis=0) + v.max(axis=0)) for v in geo.vertices])
    r = np.array([np.linalg.norm(v - ci, axis=1).max() for v, ci in zip(geo.vertices, c)])
    return c, r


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


def _far_bound(geo: RobotGeometry, g: int, poses: np.ndarray, bound: np.ndarray, box: tuple,
               chunk: int = 32, max_chunks: int = 2) -> float:
    """A lower bound of geometry g's smallest distance to the phantom over all poses, as tight as
    the previous implementation's vertex-box gap where that decides it.

    min over poses of max(bound, gap between g's posed-vertex box and the phantom's box), both
    lower bounds of the distance; vertices are posed at the poses of smallest ``bound`` only, at
    most ``chunk * max_chunks`` of them: the poses left out count with their ``bound``.
    ``box`` is the phantom's (lo (3,), hi (3,)).
    """
    plo, phi_ = box
    order = np.argsort(bound, kind="stable")
    best = np.inf
    for i in range(0, min(len(order), chunk * max_chunks), chunk):
        ks = order[i:i + chunk]
        if bound[ks[0]] >= best:
            return best
        v = _posed(geo, g, poses[ks])  # [m, n, 3]
        gap = np.maximum(np.maximum(plo - v.max(axis=1), v.min(axis=1) - phi_), 0.0).max(axis=1)
        best = min(best, float(np.maximum(gap, bound[ks]).min()))
    rest = order[chunk * max_chunks:]
    return min(best, float(bound[rest[0]])) if len(rest) else best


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


@lru_cache(maxsize=8)
def _fcl_robot(inflate_arm: float, inflate_tool: float) -> tuple[list, list]:
    """fcl objects of every geometry: (plain, inflated), each a list of (CollisionObject, local (4,4))."""
    import fcl

    geo = robot_geometry()
    plain, inflated = [], []
    for g in range(len(geo.names)):
        c = {"base": inflate_arm, "arm": inflate_arm, "tool": inflate_tool}.get(geo.groups[g], 0.0)
        if geo.boxes[g] is not None:
            half, local = geo.boxes[g], geo.box_poses[g]
            plain.append((fcl.CollisionObject(fcl.Box(*(2 * half))), local))
            inflated.append((fcl.CollisionObject(fcl.Box(*(2 * (half + c)))), local))
        else:
            v, f = geo.vertices[g], geo.faces[g]
            plain.append((fcl.CollisionObject(_bvh(v, f)), np.eye(4)))
            inflated.append((fcl.CollisionObject(_bvh(v + c * _vertex_normals(v, f), f)), np.eye(4)))
    return plain, inflated


@lru_cache(maxsize=4)
def _fcl_phantom(scene: Scene):
    import fcl

    return fcl.CollisionObject(_bvh(scene.phantom_vertices, scene.phantom_faces))


def _place(obj_local, pose: np.ndarray) -> object:
    import fcl

    obj, local = obj_local
    m = pose @ local
    obj.setTransform(fcl.Transform(m[:3, :3], m[:3, 3]))
    return obj


def _collide(a, b) -> bool:
    import fcl

    return fcl.collide(a, b, fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def _distance(a, b) -> float:
    import fcl

    return float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))


def _select_phases(
    weights: np.ndarray, cfg: ProMPConfig, geo: RobotGeometry, scene: Scene, config: SafetyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample phases (T,), their q (T, 7) and joint poses (T, 8, 4, 4), and the intermediate
    phases (E,) the displacement bound asks for."""
    t = cfg.n_samples
    fine = np.linspace(0.0, 1.0, FINE * (t - 1) + 1)
    # the fine grid's basis is built once per config (cached), only the weights change per plan
    qf = promp.basis_on_grid(cfg, len(fine)) @ np.asarray(weights, dtype=float).reshape(cfg.n_joints, cfg.n_basis).T
    zs = fine[::FINE]
    poses = _batched_joint_poses(qf[::FINE])  # [T, 8, 4, 4]
    # distance from joint j's origin to the farthest point it moves, via bounding spheres
    centres, radii = _spheres(geo)
    pc = posed_centres(centres, np.asarray(geo.joints), poses)  # [T, G, 3] sphere centres in the world
    radius = np.zeros((t, 7))
    for j in range(1, 8):
        moved = geo.joints >= j
        d = np.sqrt(((pc[:, moved] - poses[:, j, None, :3, 3]) ** 2).sum(axis=2)) + radii[moved]
        radius[:, j - 1] = d.max(axis=1)
    tv = np.abs(np.diff(qf, axis=0)).reshape(t - 1, FINE, 7).sum(axis=1)  # [T-1, 7]
    bound = (tv * (np.maximum(radius[:-1], radius[1:]) + config.check_step)).sum(axis=1)  # [T-1]
    step = np.full(t - 1, config.check_step)
    if scene.has_phantom:
        tact = np.array(geo.groups) == "tactile"
        lowest = (pc[:, tact, 2] - radii[tact]).min(axis=1)  # [T], below the tactile finger
        gap = lowest - scene.surface_height(pc[:, tact, :2].reshape(-1, 2)).reshape(t, -1).max(axis=1)
        near = np.minimum(gap[:-1], gap[1:]) < config.approach_distance
        step[near] *= CONTACT_STEP_FRACTION
    n_sub = np.maximum(1, np.ceil(bound / step).astype(np.int64))
    seg = np.repeat(np.arange(t - 1), n_sub - 1)
    frac = np.concatenate([np.arange(1, n) / n for n in n_sub if n > 1]) if np.any(n_sub > 1) else np.zeros(0)
    extra = zs[seg] + frac / (t - 1)
    return zs, qf[::FINE], poses, extra


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


@dataclass(frozen=True)
class StageOutcome:
    """What a safety stage found: its result, its checks in order, and its refusal if any.

    Attributes
    ----------
    result : object
        The stage's output for the next stages (here a :class:`CollisionResult`).
    checks : tuple of Check
    refusal : (PlanRefused subclass, one-line reason) or None
    """

    result: object
    checks: tuple
    refusal: tuple | None


@dataclass(frozen=True)
class CollisionStage:
    """Stage 3 as a value: ``run`` returns a :class:`StageOutcome` and writes nowhere.

    Attributes
    ----------
    tiers : 'spheres' (tier one on) or 'boxes' (the previous filter, the benchmark's reference)
    """

    tiers: str = "spheres"
    name: ClassVar[str] = "collision"

    def run(self, weights: np.ndarray, promp_config: ProMPConfig, scene: Scene, task: str,
            config: SafetyConfig) -> StageOutcome:
        """Check the ProMP curve of ``weights``: see the module docstring for the rules."""
        return _run_collision(weights, promp_config, scene, task, config, self.tiers)


def check_collisions(
    weights: np.ndarray,
    promp_config: ProMPConfig,
    scene: Scene,
    task: str,
    config: SafetyConfig,
    report: SafetyReport,
    tiers: str = "spheres",
) -> CollisionResult:
    """Run stage 3 on the ProMP curve of ``weights``; add its checks to ``report``.

    ``tiers='boxes'`` replaces tier one by the previous implementation's filter (every mesh
    vertex posed at every check pose, axis-aligned boxes): the reference the benchmark compares
    with. Refusals and check names are the same; values far from contact are lower bounds of
    each filter.

    Raises
    ------
    CollisionRefusal
        A table, phantom or self-collision clearance is violated.
    IndentationRefusal
        A contact rule is violated (depth, early touch for RTP, lift-off for WPP).
    """
    outcome = CollisionStage(tiers).run(weights, promp_config, scene, task, config)
    report.checks.extend(outcome.checks)
    if outcome.refusal is not None:
        cls, reason = outcome.refusal
        raise cls(reason, report)
    return outcome.result


def _run_collision(weights, promp_config, scene, task, config, tiers) -> StageOutcome:
    checks: list[Check] = []

    def add(name: str, value: float, limit: float, passed: bool, detail: str = "") -> None:
        checks.append(Check(name, float(value), float(limit), bool(passed), detail))

    if tiers not in ("spheres", "boxes"):
        raise ValueError(f"tiers: expected 'spheres' or 'boxes', got {tiers!r}")
    geo = robot_geometry()
    model = sphere_model(geo)
    zs, qs, ps, extra = _select_phases(weights, promp_config, geo, scene, config)
    # one FK pass over the check grid: the sample poses are posed once, only the inserted
    # phases are added
    qe = promp.weights_to_trajectory(weights, promp_config, z=extra) if len(extra) else np.zeros((0, qs.shape[1]))
    order = np.argsort(np.concatenate([zs, extra]), kind="stable")
    phases = np.concatenate([zs, extra])[order]
    q = np.concatenate([qs, qe])[order]
    poses = np.concatenate([ps, _batched_joint_poses(qe)])[order]  # [K, 8, 4, 4]
    groups = np.array(geo.groups)
    ng, k_n = len(geo.names), len(phases)
    table_limit = np.where(groups == "arm", config.clearance_table, config.clearance_table_tool)
    clear_limit = np.where(groups == "tool", config.clearance_phantom_tool, config.clearance_phantom)
    clear_limit = np.where(groups == "tactile", 0.0, clear_limit)
    reach = max(REPORT_DISTANCE_RANGE, float(clear_limit.max()) + SPHERE_MARGIN)
    if tiers == "spheres":
        bounds = sphere_bounds(poses, scene, geo, model, table_limit + SPHERE_MARGIN,
                               np.full(ng, reach), reach)
        tb, pbnd, sb = bounds.table, bounds.phantom, bounds.self_pairs
    else:
        bounds = box_bounds(poses, scene, geo)
        tb, pbnd, sb = bounds.table, bounds.phantom, bounds.self_pairs
    plain, inflated = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
    stats = {"table": 0, "phantom": 0, "self": 0, "poses": k_n}

    def where(k: int | None) -> str:
        return "" if k is None else f"first at check {k} (phase {phases[k]:.4f})"

    refusals: list[tuple[type, str]] = []
    links = sorted(set(geo.links), key=geo.links.index)

    # --- table: exact from vertices wherever a sphere bound comes within the clearance, and at
    # the poses that decide the exact minimum (poses whose bound is below the lowest exact height)
    table_clear = tb.copy()  # [K, G]: exact where computed, a lower bound elsewhere
    exact = np.zeros((k_n, ng), dtype=bool)
    for g in range(ng):
        if groups[g] == "base":
            continue
        todo = tb[:, g] < table_limit[g] + SPHERE_MARGIN
        todo[int(np.argmin(tb[:, g]))] = True
        while todo.any():
            ks = np.flatnonzero(todo)
            table_clear[ks, g] = _lowest(geo, g, poses[ks]) - scene.table_height
            exact[ks, g] = True
            todo = ~exact[:, g] & (tb[:, g] < table_clear[exact[:, g], g].min())
        stats["table"] += int(exact[:, g].sum())
    for link in links:
        gs = [g for g in range(ng) if geo.links[g] == link]
        if groups[gs[0]] == "base":
            continue
        limit = float(table_limit[gs[0]])
        c = table_clear[:, gs].min(axis=1)
        k = _first(c < limit)
        add(f"collision.table.{link}", c.min(), limit, k is None, f"min height above table, m; {where(k)}")
        if k is not None:
            refusals.append((CollisionRefusal, f"{link} comes {c.min() * 1000:.1f} mm above the table "
                             f"(clearance {limit * 1000:.0f} mm) {where(k)}"))

    # --- phantom
    contact_gap = np.full(k_n, np.inf)
    if scene.has_phantom:
        phantom = _fcl_phantom(scene)
        pbox = scene.phantom_bounds
        per_geo_min = np.full(ng, np.inf)
        per_geo_first = np.full(ng, -1)
        for g in np.flatnonzero(groups != "tactile"):
            j = geo.joints[g]
            cand = np.flatnonzero(pbnd[:, g] < clear_limit[g] + SPHERE_MARGIN)
            stats["phantom"] += len(cand)
            measured = set()
            if len(cand):
                # a vertex below the surface: the link is inside the phantom
                inside = scene.depth(_posed(geo, g, poses[cand]).reshape(-1, 3))
                inside = inside.reshape(len(cand), -1).max(axis=1) > 0
                for k, ins in zip(cand, inside):
                    if ins:
                        per_geo_min[g], per_geo_first[g] = 0.0, k
                        break
                    if _collide(_place(inflated[g], poses[k, j]), phantom):
                        d = _distance(_place(plain[g], poses[k, j]), phantom)
                        measured.add(int(k))
                        per_geo_min[g] = min(per_geo_min[g], d)
                        if d < clear_limit[g]:
                            per_geo_first[g] = k
                            break
            if per_geo_first[g] < 0:
                kb = int(np.argmin(pbnd[:, g]))
                if pbnd[kb, g] < REPORT_DISTANCE_RANGE:  # near: fcl distance at the nearest pose
                    if kb not in measured:
                        per_geo_min[g] = min(per_geo_min[g], _distance(_place(plain[g], poses[kb, j]), phantom))
                else:  # far: a lower bound, the smallest over poses of max(tier one, vertex-box gap)
                    per_geo_min[g] = min(per_geo_min[g], _far_bound(geo, g, poses, pbnd[:, g], pbox))
        for link in links:
            gs = [g for g in range(ng) if geo.links[g] == link and groups[g] != "tactile"]
            if not gs:
                continue
            limit = float(clear_limit[gs[0]])
            value = float(per_geo_min[gs].min())
            firsts = [int(per_geo_first[g]) for g in gs if per_geo_first[g] >= 0]
            k = min(firsts) if firsts else None
            add(f"collision.phantom.{link}", value, limit, k is None,
                       f"min distance to phantom, m (fcl distance near, sphere lower bound far, up to "
                       f"{reach:g} m); {where(k)}")
            if k is not None:
                refusals.append((CollisionRefusal, f"{link} comes within {value * 1000:.1f} mm of the phantom "
                                 f"(clearance {limit * 1000:.0f} mm) {where(k)}"))

        # --- tactile finger: indentation and contact rules
        tg = np.flatnonzero(groups == "tactile")
        local = np.concatenate([geo.vertices[g] for g in tg] + [geo.contact_point[None]])
        if np.any(np.asarray(geo.joints)[tg] != 7):
            raise RuntimeError("the tactile finger is expected on joint 7")
        pts = _transform(poses[:, 7], local)  # [K, n_t + 1, 3], the contact point last
        depth = scene.normal_depth(pts.reshape(-1, 3)).reshape(k_n, -1)  # along the skin's normal
        deepest = depth.max(axis=1)
        contact_gap = -deepest
        k = _first(deepest > config.indentation_limit)
        add("contact.indentation", deepest.max(), config.indentation_limit, k is None,
                   f"deepest tactile-finger point below the phantom surface (along its normal), m; {where(k)}")
        if k is not None:
            refusals.append((IndentationRefusal, f"tactile finger {deepest.max() * 1000:.1f} mm below the phantom "
                             f"surface (limit {config.indentation_limit * 1000:.1f} mm) {where(k)}"))
        cdepth = depth[:, -1]
        if task in ("rtp", "transfer"):
            # phase of the contact window: normalised joint-space arc length (time-law free, and
            # what stage 6 recomputes from the 1 kHz samples); a transfer may also touch at its start
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
            early = arc < (1.0 - config.rtp_contact_window) * arc[-1]
            if task == "transfer":
                early &= arc > config.rtp_contact_window * arc[-1]
            touch = early & (deepest > 0)
            for kk in np.flatnonzero(early & ~touch & (pbnd[:, tg].min(axis=1) <= SPHERE_MARGIN)):
                if any(_collide(_place(plain[g], poses[kk, 7]), phantom) for g in tg):
                    touch[kk] = True
                    break
            k = _first(touch)
            early_depth = float(deepest[early].max()) if early.any() else -np.inf
            add("contact.rtp_early_touch", early_depth, 0.0, k is None,
                       f"deepest tactile point before {1 - config.rtp_contact_window:g} of the path (must not touch), m; "
                       f"{where(k)}")
            if k is not None:
                refusals.append((IndentationRefusal, f"tactile finger touches the phantom outside the contact "
                                 f"window ({config.rtp_contact_window:g} of the path) {where(k)}"))
            add("contact.rtp_end_depth", cdepth[-1], config.indentation_limit, True,
                       "contact-point depth at the end (info; > 0 = pressing), m")
        else:
            lift = -cdepth
            k = _first(lift > config.wpp_max_lift)
            add("contact.wpp_lift", lift.max(), config.wpp_max_lift, k is None,
                       f"highest contact point above the surface along the path, m; {where(k)}")
            if k is not None:
                refusals.append((IndentationRefusal, f"contact point lifts {lift.max() * 1000:.1f} mm off the surface "
                                 f"(limit {config.wpp_max_lift * 1000:.0f} mm) {where(k)}"))
    else:
        add("contact.phantom_present", 0.0, 1.0, True,
                   "no phantom in the scene: phantom and contact rules not checked")

    # --- self-collision on the SRDF pairs whose spheres overlap
    pa, pb = geo.self_pairs[:, 0], geo.self_pairs[:, 1]
    hits, first_self = 0, None
    flagged = np.nonzero(sb < SPHERE_MARGIN)
    stats["self"] = int(len(flagged[0]))
    for kk, p in zip(*flagged):
        a, b = int(pa[p]), int(pb[p])
        if _collide(_place(plain[a], poses[kk, geo.joints[a]]), _place(plain[b], poses[kk, geo.joints[b]])):
            hits += 1
            if first_self is None:
                first_self = (int(kk), geo.names[a], geo.names[b])
                break
    add("collision.self", hits, 0, hits == 0,
               f"self-collisions on {len(pa)} SRDF pairs" + ("" if first_self is None else
               f"; {first_self[1]} x {first_self[2]} {where(first_self[0])}"))
    if first_self is not None:
        refusals.append((CollisionRefusal, f"self-collision {first_self[1]} x {first_self[2]} {where(first_self[0])}"))
    add("collision.check_poses", k_n, 0, True,
               f"poses checked (no point moves more than {config.check_step * 1000:g} mm between two); "
               f"tier one ({tiers}) left {stats['table']} table, {stats['phantom']} phantom and "
               f"{stats['self']} pair checks to the meshes")

    if refusals:
        # a finger pressed too deep also brings the hand and right finger close to the skin:
        # the indentation is then the cause worth naming; otherwise collisions come first
        rank = {IndentationRefusal: 0, CollisionRefusal: 1}
        deep = any(cls is IndentationRefusal and "below the phantom" in why for cls, why in refusals)
        refusals.sort(key=lambda r: rank.get(r[0], 2) if deep else (0 if r[0] is CollisionRefusal else 1))
        cls, reason = refusals[0]
        more = len(refusals) - 1
        return StageOutcome(None, tuple(checks), (cls, reason + (f" (and {more} more violation(s) in the report)" if more else "")))
    result = CollisionResult(phases=phases, contact_gap=contact_gap, n_checks=k_n, q=q, poses=poses, tier_two=stats)
    return StageOutcome(result, tuple(checks), None)
