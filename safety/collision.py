"""Stage 3: collision and contact check of the ProMP curve, in two tiers (spheres, then python-fcl).

Check poses (:mod:`deepmp_edge.safety.check_grid`)
    Every trajectory sample, plus intermediate phases so that no point of any link moves more
    than ``check_step`` between two checks (``check_step / 5`` where the tactile finger is within
    ``approach_distance`` of the phantom). Between two checks the clearances below hold up to
    that step. All check poses are posed in one batched forward-kinematics pass.

Tier one (:mod:`deepmp_edge.safety.sphere_tier`, all poses at once)
    Every geometry is enclosed by spheres; lower bounds on its height above the table, its
    distance to the phantom (a conservative height-field bound) and the gap to the other link
    of each self-collision pair are computed for every check pose in one vectorised pass (one
    bounding ball per geometry first, its spheres only where that ball comes near). A (pose,
    geometry) whose bound clears the rule by ``SPHERE_MARGIN`` is proven clear: tier two never
    sees it. Tier one only ever skips work; it never refuses and never accepts on its own where
    a sphere comes within the margin (a test draws poses near the table and the dome and checks
    that tier one never clears what the mesh check refuses).

Tier two: the meshes (:mod:`deepmp_edge.safety.mesh_tier`), where tier one is not sure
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
    Self-collision: the SRDF's remaining pairs whose spheres overlap, fcl ``collide``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from deepmp_edge.core.promp import ProMPConfig

from deepmp_edge.safety.check_grid import check_grid
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.mesh_tier import (
    _collide,
    _distance,
    _far_bound,
    _fcl_phantom,
    _fcl_robot,
    _lowest,
    _place,
    _posed,
    _transform,
    posed_vertices,
)
from deepmp_edge.safety.report import Check, CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.robot_geometry import joint_poses as _batched_joint_poses
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.sphere_tier import SphereBounds, box_bounds, sphere_bounds
from deepmp_edge.safety.spheres import SPHERE_MARGIN, sphere_model

__all__ = ["CollisionResult", "CollisionStage", "StageOutcome", "SphereBounds", "box_bounds", "check_collisions",
           "joint_poses", "posed_vertices", "sphere_bounds"]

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



@dataclass
class _Findings:
    """The checks and refusals stage 3 collects while it runs (local to one call)."""

    phases: np.ndarray
    checks: list = field(default_factory=list)
    refusals: list = field(default_factory=list)

    def add(self, name: str, value: float, limit: float, passed: bool, detail: str = "") -> None:
        self.checks.append(Check(name, float(value), float(limit), bool(passed), detail))

    def where(self, k: int | None) -> str:
        return "" if k is None else f"first at check {k} (phase {self.phases[k]:.4f})"


def _run_collision(weights, promp_config, scene, task, config, tiers) -> StageOutcome:
    if tiers not in ("spheres", "boxes"):
        raise ValueError(f"tiers: expected 'spheres' or 'boxes', got {tiers!r}")
    geo = robot_geometry()
    model = sphere_model(geo)
    phases, q, poses = check_grid(weights, promp_config, geo, scene, config)
    groups = np.array(geo.groups)
    ng, k_n = len(geo.names), len(phases)
    table_limit = np.where(groups == "arm", config.clearance_table, config.clearance_table_tool)
    clear_limit = np.where(groups == "tool", config.clearance_phantom_tool, config.clearance_phantom)
    clear_limit = np.where(groups == "tactile", 0.0, clear_limit)
    reach = max(REPORT_DISTANCE_RANGE, float(clear_limit.max()) + SPHERE_MARGIN)
    if tiers == "spheres":
        bounds = sphere_bounds(poses, scene, geo, model, table_limit + SPHERE_MARGIN,
                               np.full(ng, reach), reach)
    else:
        bounds = box_bounds(poses, scene, geo)
    stats = {"table": 0, "phantom": 0, "self": 0, "poses": k_n}
    found = _Findings(phases)
    links = sorted(set(geo.links), key=geo.links.index)

    _table_rule(found, geo, poses, scene, bounds.table, table_limit, links, stats)
    contact_gap = np.full(k_n, np.inf)
    if scene.has_phantom:
        _phantom_rule(found, geo, poses, scene, bounds.phantom, clear_limit, reach, links, config, stats)
        contact_gap = _contact_rules(found, geo, poses, q, scene, bounds.phantom, task, config)
    else:
        found.add("contact.phantom_present", 0.0, 1.0, True,
                  "no phantom in the scene: phantom and contact rules not checked")
    _self_rule(found, geo, poses, bounds.self_pairs, config, stats)
    found.add("collision.check_poses", k_n, 0, True,
              f"poses checked (no point moves more than {config.check_step * 1000:g} mm between two); "
              f"tier one ({tiers}) left {stats['table']} table, {stats['phantom']} phantom and "
              f"{stats['self']} pair checks to the meshes")

    checks, refusals = tuple(found.checks), found.refusals
    if refusals:
        # a finger pressed too deep also brings the hand and right finger close to the skin:
        # the indentation is then the cause worth naming; otherwise collisions come first
        rank = {IndentationRefusal: 0, CollisionRefusal: 1}
        deep = any(cls is IndentationRefusal and "below the phantom" in why for cls, why in refusals)
        refusals.sort(key=lambda r: rank.get(r[0], 2) if deep else (0 if r[0] is CollisionRefusal else 1))
        cls, reason = refusals[0]
        more = len(refusals) - 1
        return StageOutcome(None, checks, (cls, reason + (f" (and {more} more violation(s) in the report)" if more else "")))
    result = CollisionResult(phases=phases, contact_gap=contact_gap, n_checks=k_n, q=q, poses=poses, tier_two=stats)
    return StageOutcome(result, checks, None)


def _table_rule(found: _Findings, geo: RobotGeometry, poses: np.ndarray, scene: Scene, tb: np.ndarray,
                table_limit: np.ndarray, links: list, stats: dict) -> None:
    """Table clearance: exact from vertices wherever a sphere bound (tb, (K, G)) comes within the
    clearance, and at the poses that decide the exact minimum (poses whose bound is below the
    lowest exact height)."""
    groups = np.array(geo.groups)
    k_n, ng = tb.shape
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
        found.add(f"collision.table.{link}", c.min(), limit, k is None, f"min height above table, m; {found.where(k)}")
        if k is not None:
            found.refusals.append((CollisionRefusal, f"{link} comes {c.min() * 1000:.1f} mm above the table "
                                   f"(clearance {limit * 1000:.0f} mm) {found.where(k)}"))


def _phantom_rule(found: _Findings, geo: RobotGeometry, poses: np.ndarray, scene: Scene, pbnd: np.ndarray,
                  clear_limit: np.ndarray, reach: float, links: list, config: SafetyConfig, stats: dict) -> None:
    """Phantom clearance of every non-tactile geometry: fcl where tier one's bound (pbnd, (K, G))
    comes within the clearance plus the margin; the report's distance as the module says."""
    groups = np.array(geo.groups)
    ng = len(geo.names)
    plain, inflated = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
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
        found.add(f"collision.phantom.{link}", value, limit, k is None,
                  f"min distance to phantom, m (fcl distance near, sphere lower bound far, up to "
                  f"{reach:g} m); {found.where(k)}")
        if k is not None:
            found.refusals.append((CollisionRefusal, f"{link} comes within {value * 1000:.1f} mm of the phantom "
                                   f"(clearance {limit * 1000:.0f} mm) {found.where(k)}"))


def _contact_rules(found: _Findings, geo: RobotGeometry, poses: np.ndarray, q: np.ndarray, scene: Scene,
                   pbnd: np.ndarray, task: str, config: SafetyConfig) -> np.ndarray:
    """The tactile finger's indentation and contact rules; returns the contact gap (K,)."""
    groups = np.array(geo.groups)
    k_n = len(poses)
    plain, _ = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    tg = np.flatnonzero(groups == "tactile")
    local = np.concatenate([geo.vertices[g] for g in tg] + [geo.contact_point[None]])
    if np.any(np.asarray(geo.joints)[tg] != 7):
        raise RuntimeError("the tactile finger is expected on joint 7")
    pts = _transform(poses[:, 7], local)  # [K, n_t + 1, 3], the contact point last
    depth = scene.normal_depth(pts.reshape(-1, 3)).reshape(k_n, -1)  # along the skin's normal
    deepest = depth.max(axis=1)
    contact_gap = -deepest
    where = found.where
    k = _first(deepest > config.indentation_limit)
    found.add("contact.indentation", deepest.max(), config.indentation_limit, k is None,
              f"deepest tactile-finger point below the phantom surface (along its normal), m; {where(k)}")
    if k is not None:
        found.refusals.append((IndentationRefusal, f"tactile finger {deepest.max() * 1000:.1f} mm below the phantom "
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
        found.add("contact.rtp_early_touch", early_depth, 0.0, k is None,
                  f"deepest tactile point before {1 - config.rtp_contact_window:g} of the path (must not touch), m; "
                  f"{where(k)}")
        if k is not None:
            found.refusals.append((IndentationRefusal, f"tactile finger touches the phantom outside the contact "
                                   f"window ({config.rtp_contact_window:g} of the path) {where(k)}"))
        found.add("contact.rtp_end_depth", cdepth[-1], config.indentation_limit, True,
                  "contact-point depth at the end (info; > 0 = pressing), m")
    else:
        lift = -cdepth
        k = _first(lift > config.wpp_max_lift)
        found.add("contact.wpp_lift", lift.max(), config.wpp_max_lift, k is None,
                  f"highest contact point above the surface along the path, m; {where(k)}")
        if k is not None:
            found.refusals.append((IndentationRefusal, f"contact point lifts {lift.max() * 1000:.1f} mm off the surface "
                                   f"(limit {config.wpp_max_lift * 1000:.0f} mm) {where(k)}"))
    return contact_gap


def _self_rule(found: _Findings, geo: RobotGeometry, poses: np.ndarray, sb: np.ndarray, config: SafetyConfig,
               stats: dict) -> None:
    """Self-collision: fcl ``collide`` on the SRDF pairs whose sphere gap (sb, (K, P)) is within the margin."""
    plain, _ = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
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
    found.add("collision.self", hits, 0, hits == 0,
              f"self-collisions on {len(pa)} SRDF pairs" + ("" if first_self is None else
              f"; {first_self[1]} x {first_self[2]} {found.where(first_self[0])}"))
    if first_self is not None:
        found.refusals.append((CollisionRefusal, f"self-collision {first_self[1]} x {first_self[2]} "
                               f"{found.where(first_self[0])}"))
