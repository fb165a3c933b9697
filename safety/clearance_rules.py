"""Stage 3's clearance rules: the table, the phantom (every geometry but the tactile finger) and
the SRDF's self-collision pairs, each decided by tier one (:mod:`deepmp_edge.safety.sphere_tier`)
where its bound clears the rule and by the meshes (:mod:`deepmp_edge.safety.mesh_tier`) elsewhere;
see :mod:`deepmp_edge.safety.collision` for the rules and the report's values.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.findings import Findings, first_index
from deepmp_edge.safety.mesh_tier import _collide, _distance, _fcl_phantom, _fcl_robot, _lowest, _place, _placement, _posed, _put
from deepmp_edge.safety.report import CollisionRefusal
from deepmp_edge.safety.robot_geometry import RobotGeometry, norm3
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.spheres import SPHERE_MARGIN
from deepmp_edge.safety.sphere_tier import TierOne

__all__ = ["table_rule", "phantom_rule", "self_rule", "REPORT_DISTANCE_RANGE", "LADDER"]

#: Links whose spheres come nearer than this get an fcl distance for the report.
REPORT_DISTANCE_RANGE = 0.05
#: Extra inflations (m, largest first) tried before the clearance's own copy at a candidate pose:
#: the first that does not collide proves the clearance along the next that much of travel.
LADDER = (0.008, 0.004)


def table_rule(found: Findings, geo: RobotGeometry, poses: np.ndarray, scene: Scene, tier: TierOne,
                table_limit: np.ndarray, links: list, stats: dict) -> None:
    """Table clearance: exact from vertices wherever tier one's bound (ball and posed vertex box)
    comes within the clearance plus the margin, and at the poses that decide the exact minimum:
    the pose of the smallest bound, then the others in order of their bound (in chunks of 8,
    16, ...) while that is below the lowest exact height found (no other pose can be lower: its
    height is at least its bound). Computing a pose's lowest vertex is one small product,
    cheaper than refining its bound to the spheres first."""
    groups = np.array(geo.groups)
    k_n, ng = len(poses), len(geo.names)
    table_clear = np.empty((k_n, ng))  # exact where computed, a lower bound elsewhere
    for g in range(ng):
        if groups[g] == "base":
            table_clear[:, g] = np.inf
            continue
        tb = tier.table_ball(g)
        exact = tb < table_limit[g] + SPHERE_MARGIN
        exact[int(np.argmin(tb))] = True
        ks = np.flatnonzero(exact)
        tb[ks] = _lowest(geo, g, poses[ks]) - scene.table_height
        best = tb[ks].min()
        rest = np.flatnonzero(~exact)
        rest = rest[np.argsort(tb[rest], kind="stable")]  # the others by their bound, lowest first
        i, chunk = 0, 8
        while i < len(rest) and tb[rest[i]] < best:  # a pose whose bound is not below the lowest
            ks = rest[i:i + chunk]  # exact height found cannot be lower: the minimum is exact
            ks = ks[tb[ks] < best]
            tb[ks] = _lowest(geo, g, poses[ks]) - scene.table_height
            exact[ks] = True
            best = min(best, tb[ks].min())
            i, chunk = i + chunk, 2 * chunk
        table_clear[:, g] = tb
        stats["table"] += int(exact.sum())
    for link in links:
        gs = [g for g in range(ng) if geo.links[g] == link]
        if groups[gs[0]] == "base":
            continue
        limit = float(table_limit[gs[0]])
        c = table_clear[:, gs].min(axis=1)
        k = first_index(c < limit)
        found.add(f"collision.table.{link}", c.min(), limit, k is None, f"min height above table, m; {found.where(k)}")
        if k is not None:
            found.refusals.append((CollisionRefusal, f"{link} comes {c.min() * 1000:.1f} mm above the table "
                                   f"(clearance {limit * 1000:.0f} mm) {found.where(k)}"))


def _nearest(tier: TierOne, g: int, reach: float, b: np.ndarray) -> tuple[int, float, np.ndarray]:
    """The pose where geometry g's sphere bound to the phantom (up to ``reach``) is smallest
    (first of equals), that bound, and the bound at every pose (K,) (ball level where the
    spheres were not needed), from its ball bound ``b`` (K,; refined in place). Branch and
    bound: poses are refined to the spheres in order of their ball bound while that is not
    above the smallest sphere bound found (and below ``reach``: beyond it every bound is the
    far kind)."""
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


def _next_check(verts: np.ndarray, inside: np.ndarray, i: int, margin: float, window: int = 64) -> int:
    """The first candidate after ``i`` that the clearance proven at ``i`` with ``margin`` to
    spare does not cover: one inside the phantom, or one where some vertex has moved ``margin``
    or more from where it was at ``i`` (verts (m, n, 3) at the candidates; a geometry lies in
    its vertices' convex hull, and a rigid motion's displacement is largest at a vertex, so the
    distance to the phantom drops by at most that much)."""
    m = len(verts)
    j = i + 1
    if margin <= 0.0:  # nothing to spare: every displacement is >= 0, the next candidate is due
        return min(j, m)
    width = 4  # windows of 4, 8, ... up to ``window`` candidates: most proofs stop within a few
    while j < m:
        w = slice(j, min(m, j + width))
        disp = norm3(verts[w] - verts[i]).max(axis=1)
        stop = np.flatnonzero((disp >= margin) | inside[w])
        if len(stop):
            return j + int(stop[0])
        j += width
        width = min(2 * width, window)
    return m


@lru_cache(maxsize=4)
def _copies(arm: float, tool: float) -> tuple:
    """The fcl copies of every geometry: plain, inflated by its clearance, and by each ``LADDER``
    step more ((step, copies) pairs), each object built on its first use; checked once that all
    copies of a geometry share its local pose (one placement per candidate serves them all)."""
    plain, inflated = _fcl_robot(arm, tool)
    ladder = [(d, _fcl_robot(arm + d, tool + d)[1]) for d in LADDER]
    for g in range(len(plain)):
        if not all(np.array_equal(c.local(g), plain.local(g)) for c in [inflated] + [cs for _, cs in ladder]):
            raise RuntimeError(f"geometry {g}: the inflated copies' local pose differs from the plain one")
    return plain, inflated, ladder


def phantom_rule(found: Findings, geo: RobotGeometry, poses: np.ndarray, scene: Scene, tier: TierOne,
                 clear_limit: np.ndarray, reach: float, links: list, config: SafetyConfig, stats: dict) -> None:
    """Phantom clearance of every non-tactile geometry: fcl where tier one's bound, taken up to
    the geometry's own clearance plus the margin (the footprint of the height-field bound is
    that much around each sphere), comes within it; the report's distance as the module says
    (the nearest pose by the bound up to ``reach``).

    Along the candidates (in phase order) a clearance proven at one pose with room to spare
    carries forward (:func:`_next_check`): a copy inflated by the clearance plus ``d``
    (``LADDER``) that does not collide proves the distance at least clearance + d, an fcl
    distance its own excess; the next candidates whose vertices all stay within that of where
    they were need no fcl call."""
    groups = np.array(geo.groups)
    ng = len(geo.names)
    plain, inflated, ladder = _copies(config.clearance_phantom, config.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    per_geo_min = np.full(ng, np.inf)
    per_geo_first = np.full(ng, -1)
    gs = np.flatnonzero(groups != "tactile")
    thr = clear_limit[gs] + SPHERE_MARGIN  # each geometry's bound is asked up to its clearance plus the margin
    bounds = tier.phantoms(gs, thr)  # [K, n], in one pass for the balls
    balls = tier.phantom_balls(gs, np.full(len(gs), reach))  # [K, n]: the report distance's start
    for col, g in enumerate(gs):
        j = geo.joints[g]
        clear = float(clear_limit[g])
        cand = np.flatnonzero(bounds[:, col] < thr[col])
        stats["phantom"] += len(cand)
        measured = set()
        if len(cand):
            verts = _posed(geo, g, poses[cand])  # [m, n, 3]
            # a vertex below the surface: the link is inside the phantom
            inside = scene.any_inside(verts)
            i = 0
            while i < len(cand):
                k = int(cand[i])
                if inside[i]:
                    per_geo_min[g], per_geo_first[g] = 0.0, k
                    break
                spare = 0.0
                tf = _placement(plain[g], poses[k, j])  # every copy of g shares its local pose
                for extra, copies in ladder:
                    if not _collide(_put(copies[g], tf), phantom):
                        spare = extra
                        break
                else:
                    if _collide(_put(inflated[g], tf), phantom):
                        d = _distance(_put(plain[g], tf), phantom)
                        measured.add(k)
                        per_geo_min[g] = min(per_geo_min[g], d)
                        if d < clear:
                            per_geo_first[g] = k
                            break
                        spare = d - clear
                i = _next_check(verts, inside, i, spare)
        if per_geo_first[g] < 0:
            kb, nearest, bound = _nearest(tier, g, reach, balls[:, col])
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


def self_rule(found: Findings, geo: RobotGeometry, poses: np.ndarray, sb: np.ndarray, config: SafetyConfig,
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
