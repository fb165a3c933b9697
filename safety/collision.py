"""Stage 3: collision and contact check of the ProMP curve with python-fcl.

Check poses
    Every trajectory sample, plus intermediate phases so that no point of any link moves more
    than ``check_step`` between two checks (``check_step / 5`` where the tactile finger is within
    ``approach_distance`` of the phantom). The bound for the segment between two samples is
    sum_j TV_j * R_j, with TV_j the joint's total variation over the segment (on a 4x finer phase
    grid) and R_j the largest distance from joint j's origin to any vertex of the links it moves
    (measured at both ends, plus the step as slack). Between two checks the clearances below
    hold up to that step.

Table
    The lowest point of a polyhedron is a vertex, so the height of each link above the table is
    computed exactly from its posed vertices (meshes and box corners). ``panda_link0`` is exempt.

Phantom
    A cheap conservative filter, then an exact test. Links whose bounding box comes within their
    clearance of the phantom's are collided (fcl ``collide``) as copies inflated by the clearance
    (vertices pushed out along their normals, boxes grown); each flagged pose is confirmed with an
    fcl ``distance`` query on the true geometry, and any vertex below the phantom surface
    (a link inside the phantom, which a surface mesh cannot report) fails at once.
    The tactile finger (left finger and patch) may touch: no point of it may be deeper than
    ``indentation_limit`` below the surface; for RTP it may not touch at all before the final
    ``rtp_contact_window`` of the phase; for WPP the contact point must stay within
    [-``wpp_max_lift``, ``indentation_limit``] of the surface along the whole path.

Self-collision
    The SRDF's remaining pairs, bounding-box culled, then fcl ``collide``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import load_panda

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.scene import Scene

__all__ = ["CollisionResult", "check_collisions", "joint_poses", "posed_vertices"]

#: Subdivision of each trajectory segment used to measure joint total variation.
FINE = 4
#: Check step near the phantom, as a fraction of ``check_step``.
CONTACT_STEP_FRACTION = 0.2
#: Links whose bounding box comes nearer than this get an fcl distance for the report.
REPORT_DISTANCE_RANGE = 0.05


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
    """

    phases: np.ndarray
    contact_gap: np.ndarray
    n_checks: int


def joint_poses(q: np.ndarray) -> np.ndarray:
    """base <- joint placements, shape (K, 8, 4, 4) for q (K, 7); index 0 is the fixed base."""
    import pinocchio as pin

    panda = load_panda()
    model = panda.model
    data = model.createData()
    out = np.empty((len(q), 8, 4, 4))
    out[:, 0] = np.eye(4)
    for k, qk in enumerate(q):
        pin.forwardKinematics(model, data, qk)
        for j in range(1, 8):
            out[k, j] = data.oMi[j].homogeneous
    return out


def posed_vertices(geo: RobotGeometry, poses: np.ndarray) -> np.ndarray:
    """World vertices of all geometries, shape (K, sum n_g, 3), geometries in order."""
    parts = []
    for j, v in _vertices_by_joint(geo):
        m = poses[:, j]  # [K, 4, 4]
        # w[n, k] = R_k v_n as a batched 3x3 matmul (measured 3.5 ms for 800 poses x 152 vertices,
        # against 17 ms for one skinny (n, 3) x (3, 3K) BLAS product and 6 ms broadcast)
        w = np.matmul(m[None, :, :3, :3], v[:, None, :, None])[..., 0]  # [n_j, K, 3]
        parts.append(w + m[None, :, :3, 3])  # [n_j, K, 3]
    return np.concatenate(parts, axis=0).transpose(1, 0, 2)  # [K, Nv, 3] (a view)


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
) -> np.ndarray:
    """Sample phases plus the intermediate phases the displacement bound asks for."""
    t = cfg.n_samples
    fine = np.linspace(0.0, 1.0, FINE * (t - 1) + 1)
    qf = promp.weights_to_trajectory(weights, cfg, z=fine)  # [F, 7]
    zs = fine[::FINE]
    poses = joint_poses(qf[::FINE])  # [T, 8, 4, 4]
    # distance from joint j's origin to the farthest point it moves, via bounding spheres
    centres, radii = _spheres(geo)
    pg = poses[:, geo.joints]  # [T, G, 4, 4]
    pc = np.matmul(centres[None, :, None, :], pg[:, :, :3, :3].transpose(0, 1, 3, 2))[:, :, 0]
    pc += pg[:, :, :3, 3]  # [T, G, 3] sphere centres in the world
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
    return np.sort(np.concatenate([zs, zs[seg] + frac / (t - 1)]))


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def check_collisions(
    weights: np.ndarray,
    promp_config: ProMPConfig,
    scene: Scene,
    task: str,
    config: SafetyConfig,
    report: SafetyReport,
) -> CollisionResult:
    """Run stage 3 on the ProMP curve of ``weights``; add its checks to ``report``.

    Raises
    ------
    CollisionRefusal
        A table, phantom or self-collision clearance is violated.
    IndentationRefusal
        A contact rule is violated (depth, early touch for RTP, lift-off for WPP).
    """
    geo = robot_geometry()
    phases = _select_phases(weights, promp_config, geo, scene, config)
    q = promp.weights_to_trajectory(weights, promp_config, z=phases)
    poses = joint_poses(q)  # [K, 8, 4, 4]
    verts = posed_vertices(geo, poses)  # [K, Nv, 3]
    counts = np.array([len(v) for v in geo.vertices])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    groups = np.array(geo.groups)
    ng, k_n = len(geo.names), len(phases)
    zmin = np.minimum.reduceat(verts[:, :, 2], starts, axis=1)  # [K, G]
    lo = np.minimum.reduceat(verts, starts, axis=1)  # [K, G, 3]
    hi = np.maximum.reduceat(verts, starts, axis=1)
    plain, inflated = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)

    def where(k: int | None) -> str:
        return "" if k is None else f"first at check {k} (phase {phases[k]:.4f})"

    refusals: list[tuple[type, str]] = []
    links = sorted(set(geo.links), key=geo.links.index)

    # --- table: exact, from vertices
    table_clear = zmin - scene.table_height  # [K, G]
    for link in links:
        gs = [g for g in range(ng) if geo.links[g] == link]
        if groups[gs[0]] == "base":
            continue
        limit = config.clearance_table if groups[gs[0]] == "arm" else config.clearance_table_tool
        c = table_clear[:, gs].min(axis=1)
        k = _first(c < limit)
        report.add(f"collision.table.{link}", c.min(), limit, k is None, f"min height above table, m; {where(k)}")
        if k is not None:
            refusals.append((CollisionRefusal, f"{link} comes {c.min() * 1000:.1f} mm above the table "
                             f"(clearance {limit * 1000:.0f} mm) {where(k)}"))

    # --- phantom
    contact_gap = np.full(k_n, np.inf)
    if scene.has_phantom:
        phantom = _fcl_phantom(scene)
        plo, phi_ = scene.phantom_bounds
        gap = np.maximum(np.maximum(plo - hi, lo - phi_), 0.0).max(axis=2)  # [K, G] lower bound
        clear_limit = np.where(groups == "tool", config.clearance_phantom_tool, config.clearance_phantom)
        per_geo_min = np.full(ng, np.inf)
        per_geo_first = np.full(ng, -1)
        for g in np.flatnonzero(groups != "tactile"):
            cand = np.flatnonzero(gap[:, g] < clear_limit[g])
            if len(cand):
                # a vertex below the surface: the link is inside the phantom
                inside = scene.depth(verts[cand, starts[g]:starts[g] + counts[g]].reshape(-1, 3))
                inside = inside.reshape(len(cand), -1).max(axis=1) > 0
                for k, ins in zip(cand, inside):
                    if ins:
                        per_geo_min[g], per_geo_first[g] = 0.0, k
                        break
                    if _collide(_place(inflated[g], poses[k, geo.joints[g]]), phantom):
                        d = _distance(_place(plain[g], poses[k, geo.joints[g]]), phantom)
                        per_geo_min[g] = min(per_geo_min[g], d)
                        if d < clear_limit[g]:
                            per_geo_first[g] = k
                            break
            if per_geo_first[g] < 0:
                kbest = int(np.argmin(gap[:, g]))
                if gap[kbest, g] < REPORT_DISTANCE_RANGE:
                    d = _distance(_place(plain[g], poses[kbest, geo.joints[g]]), phantom)
                    per_geo_min[g] = min(per_geo_min[g], d)
                else:
                    per_geo_min[g] = min(per_geo_min[g], gap[kbest, g])
        for link in links:
            gs = [g for g in range(ng) if geo.links[g] == link and groups[g] != "tactile"]
            if not gs:
                continue
            limit = float(clear_limit[gs[0]])
            value = float(per_geo_min[gs].min())
            firsts = [int(per_geo_first[g]) for g in gs if per_geo_first[g] >= 0]
            k = min(firsts) if firsts else None
            report.add(f"collision.phantom.{link}", value, limit, k is None,
                       f"min distance to phantom, m (fcl distance near, box-gap lower bound far); {where(k)}")
            if k is not None:
                refusals.append((CollisionRefusal, f"{link} comes within {value * 1000:.1f} mm of the phantom "
                                 f"(clearance {limit * 1000:.0f} mm) {where(k)}"))

        # --- tactile finger: indentation and contact rules
        tact = np.flatnonzero(np.repeat(groups == "tactile", counts))
        pts = np.concatenate([verts[:, tact], np.einsum("kab,b->ka", poses[:, 7, :3, :3], geo.contact_point)[:, None]
                              + poses[:, 7, None, :3, 3]], axis=1)  # [K, n_t + 1, 3]
        depth = scene.normal_depth(pts.reshape(-1, 3)).reshape(k_n, -1)  # along the skin's normal
        deepest = depth.max(axis=1)
        contact_gap = -deepest
        k = _first(deepest > config.indentation_limit)
        report.add("contact.indentation", deepest.max(), config.indentation_limit, k is None,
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
            tg = np.flatnonzero(groups == "tactile")
            for kk in np.flatnonzero(early & ~touch & (gap[:, tg].min(axis=1) <= 0)):
                if any(_collide(_place(plain[g], poses[kk, 7]), phantom) for g in tg):
                    touch[kk] = True
                    break
            k = _first(touch)
            early_depth = float(deepest[early].max()) if early.any() else -np.inf
            report.add("contact.rtp_early_touch", early_depth, 0.0, k is None,
                       f"deepest tactile point before {1 - config.rtp_contact_window:g} of the path (must not touch), m; "
                       f"{where(k)}")
            if k is not None:
                refusals.append((IndentationRefusal, f"tactile finger touches the phantom outside the contact "
                                 f"window ({config.rtp_contact_window:g} of the path) {where(k)}"))
            report.add("contact.rtp_end_depth", cdepth[-1], config.indentation_limit, True,
                       "contact-point depth at the end (info; > 0 = pressing), m")
        else:
            lift = -cdepth
            k = _first(lift > config.wpp_max_lift)
            report.add("contact.wpp_lift", lift.max(), config.wpp_max_lift, k is None,
                       f"highest contact point above the surface along the path, m; {where(k)}")
            if k is not None:
                refusals.append((IndentationRefusal, f"contact point lifts {lift.max() * 1000:.1f} mm off the surface "
                                 f"(limit {config.wpp_max_lift * 1000:.0f} mm) {where(k)}"))
    else:
        report.add("contact.phantom_present", 0.0, 1.0, True,
                   "no phantom in the scene: phantom and contact rules not checked")

    # --- self-collision on the SRDF pairs
    pa, pb = geo.self_pairs[:, 0], geo.self_pairs[:, 1]
    overlap = np.all((lo[:, pa] <= hi[:, pb]) & (lo[:, pb] <= hi[:, pa]), axis=2)  # [K, P]
    hits, first_self = 0, None
    for kk, p in zip(*np.nonzero(overlap)):
        a, b = int(pa[p]), int(pb[p])
        if _collide(_place(plain[a], poses[kk, geo.joints[a]]), _place(plain[b], poses[kk, geo.joints[b]])):
            hits += 1
            if first_self is None:
                first_self = (int(kk), geo.names[a], geo.names[b])
                break
    report.add("collision.self", hits, 0, hits == 0,
               f"self-collisions on {len(pa)} SRDF pairs" + ("" if first_self is None else
               f"; {first_self[1]} x {first_self[2]} {where(first_self[0])}"))
    if first_self is not None:
        refusals.append((CollisionRefusal, f"self-collision {first_self[1]} x {first_self[2]} {where(first_self[0])}"))
    report.add("collision.check_poses", k_n, 0, True,
               f"poses checked (no point moves more than {config.check_step * 1000:g} mm between two)")

    if refusals:
        # a finger pressed too deep also brings the hand and right finger close to the skin:
        # the indentation is then the cause worth naming; otherwise collisions come first
        rank = {IndentationRefusal: 0, CollisionRefusal: 1}
        deep = any(cls is IndentationRefusal and "below the phantom" in why for cls, why in refusals)
        refusals.sort(key=lambda r: rank.get(r[0], 2) if deep else (0 if r[0] is CollisionRefusal else 1))
        cls, reason = refusals[0]
        more = len(refusals) - 1
        raise cls(reason + (f" (and {more} more violation(s) in the report)" if more else ""), report)
    return CollisionResult(phases=phases, contact_gap=contact_gap, n_checks=k_n)
