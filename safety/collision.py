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
from deepmp_edge.safety.contact_rules import contact_rules
from deepmp_edge.safety.mesh_tier import (
    _collide,
    _distance,
    _fcl_phantom,
    _fcl_robot,
    _lowest,
    _place,
    _posed,
    posed_vertices,
)
from deepmp_edge.safety.report import Check, CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.robot_geometry import joint_poses as _batched_joint_poses
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.sphere_tier import FullBounds, SphereBounds, TierOne, box_bounds, sphere_bounds
from deepmp_edge.safety.spheres import SPHERE_MARGIN, sphere_model

__all__ = ["CollisionResult", "CollisionStage", "StageOutcome", "SphereBounds", "box_bounds", "check_collisions",
           "joint_poses", "posed_vertices", "sphere_bounds"]

#: Links whose spheres come nearer than this get an fcl distance for the report.
REPORT_DISTANCE_RANGE = 0.05
#: Extra inflations (m, largest first) tried before the clearance's own copy at a candidate pose:
#: the first that does not collide proves the clearance along the next that much of travel.
LADDER = (0.008, 0.004)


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
    phases, q, poses, travel = check_grid(weights, promp_config, geo, scene, config)
    groups = np.array(geo.groups)
    k_n = len(phases)
    table_limit = np.where(groups == "arm", config.clearance_table, config.clearance_table_tool)
    clear_limit = np.where(groups == "tool", config.clearance_phantom_tool, config.clearance_phantom)
    clear_limit = np.where(groups == "tactile", 0.0, clear_limit)
    reach = max(REPORT_DISTANCE_RANGE, float(clear_limit.max()) + SPHERE_MARGIN)
    tier = TierOne(poses, scene, geo, model) if tiers == "spheres" else FullBounds(box_bounds(poses, scene, geo))
    stats = {"table": 0, "phantom": 0, "self": 0, "poses": k_n}
    found = _Findings(phases)
    links = sorted(set(geo.links), key=geo.links.index)

    _table_rule(found, geo, poses, scene, tier, table_limit, links, stats)
    contact_gap = np.full(k_n, np.inf)
    if scene.has_phantom:
        _phantom_rule(found, geo, poses, travel, scene, tier, clear_limit, reach, links, config, stats)
        contact_gap = contact_rules(found, geo, poses, q, scene, tier, task, config)
    else:
        found.add("contact.phantom_present", 0.0, 1.0, True,
                  "no phantom in the scene: phantom and contact rules not checked")
    _self_rule(found, geo, poses, tier.self_pairs(SPHERE_MARGIN), config, stats)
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


def _table_rule(found: _Findings, geo: RobotGeometry, poses: np.ndarray, scene: Scene, tier: TierOne,
                table_limit: np.ndarray, links: list, stats: dict) -> None:
    """Table clearance: exact from vertices wherever tier one's bound comes within the clearance
    plus the margin, and at the poses that decide the exact minimum (branch and bound: a pose is
    computed exactly while its bound is below the lowest exact height found; a ball bound is
    refined to the spheres first)."""
    groups = np.array(geo.groups)
    k_n, ng = len(poses), len(geo.names)
    table_clear = np.empty((k_n, ng))  # exact where computed, a lower bound elsewhere
    for g in range(ng):
        if groups[g] == "base":
            table_clear[:, g] = np.inf
            continue
        tb = tier.table_ball(g)
        sph = np.zeros(k_n, dtype=bool)
        exact = np.zeros(k_n, dtype=bool)

        def refine(ks: np.ndarray) -> None:
            ks = ks[~sph[ks]]
            if len(ks):
                tb[ks] = tier.table_spheres(g, ks)
                sph[ks] = True

        def make_exact(ks: np.ndarray) -> None:
            tb[ks] = _lowest(geo, g, poses[ks]) - scene.table_height
            exact[ks] = True

        thr = table_limit[g] + SPHERE_MARGIN
        chunk = 16
        refine(np.flatnonzero(tb < thr))
        make_exact(np.flatnonzero(tb < thr))
        while True:
            best = tb[exact].min() if exact.any() else np.inf
            ks = np.flatnonzero(~exact & (tb < best))
            if not len(ks):
                break
            un = ks[~sph[ks]]
            if exact.any():  # every pose whose bound is below the lowest exact height
                if len(un):
                    refine(un)
                else:
                    make_exact(ks)
                continue
            k = ks[int(np.argmin(tb[ks]))]  # none exact yet: the pose of the smallest bound
            if sph[k]:
                make_exact(np.array([k]))
            else:  # refine the smallest ball bounds, twice as many each round
                chunk = 2 * chunk
                refine(un[np.argsort(tb[un], kind="stable")[:chunk]])
        table_clear[:, g] = tb
        stats["table"] += int(exact.sum())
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


def _nearest(tier: TierOne, g: int, reach: float) -> tuple[int, float, np.ndarray]:
    """The pose where geometry g's sphere bound to the phantom (up to ``reach``) is smallest
    (first of equals), that bound, and the bound at every pose (K,) (ball level where the
    spheres were not needed). Branch and bound: poses are refined to the spheres in order of
    their ball bound while that is not above the smallest sphere bound found (and below
    ``reach``: beyond it every bound is the far kind)."""
    b = tier.phantom_ball(g, reach)
    ref = np.zeros(len(b), dtype=bool)
    chunk = 16
    while True:
        best = b[ref].min() if ref.any() else np.inf
        ks = np.flatnonzero(~ref & (b <= best) & (b < reach))
        if not len(ks):
            break
        if not ref.any():
            chunk *= 2
            ks = ks[np.argsort(b[ks], kind="stable")[:chunk]]
        b[ks] = tier.phantom_spheres(g, ks, reach)
        ref[ks] = True
    k = int(np.argmin(b))
    return k, float(b[k]), b


def _phantom_rule(found: _Findings, geo: RobotGeometry, poses: np.ndarray, travel: np.ndarray, scene: Scene,
                  tier: TierOne, clear_limit: np.ndarray, reach: float, links: list, config: SafetyConfig,
                  stats: dict) -> None:
    """Phantom clearance of every non-tactile geometry: fcl where tier one's bound, taken up to
    the geometry's own clearance plus the margin (the footprint of the height-field bound is
    that much around each sphere), comes within it; the report's distance as the module says
    (the nearest pose by the bound up to ``reach``).

    Along the candidates (in phase order) a clearance proven at one pose carries forward: a copy
    inflated by the clearance plus ``d`` (``LADDER``) that does not collide proves the distance
    at least clearance + d there, hence above the clearance at every later pose the curve
    reaches with ``travel`` below d (no point moves farther); an fcl distance does the same with
    its excess over the clearance. Those poses need no fcl call."""
    groups = np.array(geo.groups)
    ng = len(geo.names)
    plain, inflated = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
    ladder = [(d, _fcl_robot(config.clearance_phantom + d, config.clearance_phantom_tool + d)[1]) for d in LADDER]
    phantom = _fcl_phantom(scene)
    per_geo_min = np.full(ng, np.inf)
    per_geo_first = np.full(ng, -1)
    for g in np.flatnonzero(groups != "tactile"):
        j = geo.joints[g]
        thr = float(clear_limit[g]) + SPHERE_MARGIN
        cand = np.flatnonzero(tier.phantom(g, thr) < thr)
        stats["phantom"] += len(cand)
        measured = set()
        if len(cand):
            # a vertex below the surface: the link is inside the phantom
            inside = scene.depth(_posed(geo, g, poses[cand]).reshape(-1, 3))
            inside = inside.reshape(len(cand), -1).max(axis=1) > 0
            proven = -np.inf  # travel up to which the clearance is proven
            for k, ins in zip(cand, inside):
                if ins:
                    per_geo_min[g], per_geo_first[g] = 0.0, k
                    break
                if travel[k] < proven:
                    continue
                for extra, copies in ladder:
                    if not _collide(_place(copies[g], poses[k, j]), phantom):
                        proven = travel[k] + extra
                        break
                else:
                    if _collide(_place(inflated[g], poses[k, j]), phantom):
                        d = _distance(_place(plain[g], poses[k, j]), phantom)
                        measured.add(int(k))
                        per_geo_min[g] = min(per_geo_min[g], d)
                        if d < clear_limit[g]:
                            per_geo_first[g] = k
                            break
                        proven = travel[k] + (d - clear_limit[g])
        if per_geo_first[g] < 0:
            kb, nearest, bound = _nearest(tier, g, reach)
            if nearest < REPORT_DISTANCE_RANGE:  # near: fcl distance at the nearest pose
                if kb not in measured:
                    per_geo_min[g] = min(per_geo_min[g], _distance(_place(plain[g], poses[kb, j]), phantom))
            else:  # far: tier one's lower bound (its posed vertex box against the phantom's box)
                per_geo_min[g] = min(per_geo_min[g], float(bound.min()))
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
