"""Stage 3: collision and contact check of the ProMP curve, in two tiers (spheres, then python-fcl).

Check poses (:mod:`deepmp_edge.safety.check_grid`)
    Every trajectory sample, plus intermediate phases so that no point of any link moves more
    than ``check_step`` between two checks (``check_step / 5`` where the tactile finger is within
    ``approach_distance`` of the phantom). Between two checks the clearances below hold up to
    that step. All check poses are posed in one batched forward-kinematics pass. The clearance
    rules (table, phantom, self-collision) run at the subset of them where no point moves more
    than ``check_step`` between two (:func:`~deepmp_edge.safety.check_grid.clearance_poses`:
    what stage 6's margins assume); the contact rules at every check pose.

Tier one (:mod:`deepmp_edge.safety.sphere_tier`, vectorised over poses, on demand)
    Every geometry is enclosed by spheres, one bounding ball and its posed vertex box; lower
    bounds on its height above the table, its distance to the phantom (a conservative
    height-field bound, taken up to the geometry's own clearance plus ``SPHERE_MARGIN``) and the
    gap to the other link of each self-collision pair come from the ball and box at every check
    pose, from the spheres only at the poses where those are not enough. A (pose, geometry)
    whose bound clears the rule by ``SPHERE_MARGIN`` is proven clear: tier two never sees it.
    Tier one only ever skips work; it never refuses and never accepts on its own where a sphere
    comes within the margin (a test draws poses near the table and the dome and checks that
    tier one never clears what the mesh check refuses).

Tier two: the meshes (:mod:`deepmp_edge.safety.mesh_tier`), where tier one is not sure
    Table: the lowest point of a polyhedron is a vertex, so the height of each link above the
        table is computed exactly from its posed vertices (meshes and box corners) wherever its
        ball-and-box bound comes within the clearance plus the margin, and at the poses needed to
        report the exact minimum (every pose whose bound is below the lowest exact height found),
        in one vectorised pass each. ``panda_link0`` is exempt.
    Phantom: links whose spheres come within their clearance are collided (fcl ``collide``) as
        copies inflated by the clearance (vertices pushed out along their normals, boxes grown);
        each flagged pose is confirmed with an fcl ``distance`` query on the true geometry, and any
        vertex below the phantom surface (a link inside the phantom, which a surface mesh cannot
        report) fails at once. A clearance proven with room to spare (a copy inflated by
        ``LADDER`` more that does not collide, or the distance's excess) carries along the grid
        as far as the check grid's travel bound allows: no point moves farther.
    Report distances: fcl at the pose nearest by tier one's bound (up to 5 cm), tier one's own
        lower bound (vertex box against the phantom's box) beyond.
    The tactile finger (left finger and patch) may touch (:mod:`deepmp_edge.safety.contact_rules`):
        no point of it may be deeper than ``indentation_limit`` below the surface; for RTP it may
        not touch at all before the final ``rtp_contact_window`` of the phase; for WPP the
        contact point must stay within [-``wpp_max_lift``, ``indentation_limit``] of the surface
        along the whole path. Its own rule decides its contact: it is not in the phantom
        clearance pairs.
    Self-collision: the SRDF's remaining pairs whose spheres overlap, fcl ``collide``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from deepmp_edge.core.promp import ProMPConfig

from deepmp_edge.safety.check_grid import check_grid, clearance_poses
from deepmp_edge.safety.clearance_rules import REPORT_DISTANCE_RANGE, phantom_rule, self_rule, table_rule
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.contact_rules import contact_rules
from deepmp_edge.safety.findings import Draft, Findings, StageOutcome, record
from deepmp_edge.safety.mesh_tier import posed_vertices
from deepmp_edge.safety.report import CollisionRefusal, IndentationRefusal, SafetyReport
from deepmp_edge.safety.robot_geometry import joint_poses as _batched_joint_poses
from deepmp_edge.safety.robot_geometry import robot_geometry
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.sphere_tier import FullBounds, SphereBounds, TierOne, box_bounds, sphere_bounds
from deepmp_edge.safety.spheres import SPHERE_MARGIN, sphere_model

__all__ = ["CollisionResult", "CollisionStage", "StageOutcome", "SphereBounds", "box_bounds", "check_collisions",
           "joint_poses", "posed_vertices", "sphere_bounds"]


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


@dataclass
class _Subset(Findings):
    """Findings of the rules checked at a subset of the check poses (their indices ``index``,
    (S,)): ``where`` names the check pose by its index in the whole grid, as everywhere else."""

    index: np.ndarray | None = None

    def where(self, k: int | None) -> str:
        return super().where(None if k is None else int(self.index[k]))


@dataclass(frozen=True)
class _AtPoses:
    """Tier one of the whole check grid, built only at the poses (and for the geometries) asked:
    what the contact rules need (:meth:`TierOne.subset`)."""

    poses: np.ndarray
    make: object

    def subset(self, ks: np.ndarray, geoms: np.ndarray | None = None):
        return self.make(self.poses[ks], geoms)


def joint_poses(q: np.ndarray) -> np.ndarray:
    """base <- joint placements, shape (K, 8, 4, 4) for q (K, 7); index 0 is the fixed base."""
    return _batched_joint_poses(q)


@dataclass(frozen=True)
class CollisionStage:
    """Stage 3 behind the stages' interface (:mod:`deepmp_edge.safety.findings`): ``run`` checks
    the projected weights' curve and returns a :class:`StageOutcome` (a :class:`CollisionResult`).

    Attributes
    ----------
    tiers : 'spheres' (tier one on) or 'boxes' (the previous filter, the benchmark's reference)
    """

    tiers: str = "spheres"
    name: ClassVar[str] = "collision"

    def run(self, draft: Draft) -> StageOutcome:
        """Check the ProMP curve of the projected weights: see the module docstring for the rules."""
        return _run_collision(draft.projection.weights, draft.promp_config, draft.scene, draft.task, draft.config,
                              self.tiers)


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
    return record(_run_collision(weights, promp_config, scene, task, config, tiers), report)


def _run_collision(weights, promp_config, scene, task, config, tiers) -> StageOutcome:
    if tiers not in ("spheres", "boxes"):
        raise ValueError(f"tiers: expected 'spheres' or 'boxes', got {tiers!r}")
    geo = robot_geometry()
    model = sphere_model(geo)
    phases, q, poses, travel = check_grid(weights, promp_config, geo, scene, config)
    groups = np.array(geo.groups)
    k_n = len(phases)
    sub = clearance_poses(travel, config.check_step)  # the clearance rules' poses (module head)
    table_limit = np.where(groups == "arm", config.clearance_table, config.clearance_table_tool)
    clear_limit = np.where(groups == "tool", config.clearance_phantom_tool, config.clearance_phantom)
    clear_limit = np.where(groups == "tactile", 0.0, clear_limit)
    reach = max(REPORT_DISTANCE_RANGE, float(clear_limit.max()) + SPHERE_MARGIN)
    cposes = poses[sub]

    def tier_at(p: np.ndarray, geoms: np.ndarray | None = None):
        return TierOne(p, scene, geo, model, geoms) if tiers == "spheres" else FullBounds(box_bounds(p, scene, geo))

    tier = tier_at(cposes)
    stats = {"table": 0, "phantom": 0, "self": 0, "poses": k_n, "clearance_poses": len(sub)}
    found = Findings(phases)
    cfound = _Subset(phases, found.checks, found.refusals, index=sub)  # the same lists: checks stay in order
    links = sorted(set(geo.links), key=geo.links.index)

    table_rule(cfound, geo, cposes, scene, tier, table_limit, links, stats)
    contact_gap = np.full(k_n, np.inf)
    if scene.has_phantom:
        phantom_rule(cfound, geo, cposes, scene, tier, clear_limit, reach, links, config, stats)
        # the contact rules ask tier one for the tactile finger only, for RTP and transfers only
        ctier = tier if len(sub) == k_n else _AtPoses(poses, tier_at)
        contact_gap = contact_rules(found, geo, poses, q, scene, ctier, task, config)
    else:
        found.add("contact.phantom_present", 0.0, 1.0, True,
                  "no phantom in the scene: phantom and contact rules not checked")
    self_rule(cfound, geo, cposes, tier.self_pairs(SPHERE_MARGIN), config, stats)
    found.add("collision.check_poses", k_n, 0, True,
              f"poses checked (no point moves more than {config.check_step * 1000:g} mm between two); "
              f"the clearance rules at {len(sub)} of them, no point moving more than "
              f"{config.check_step * 1000:g} mm between two of those either; "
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
