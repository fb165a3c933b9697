"""Stage 3's contact rules for the tactile finger (left finger and patch), which may touch.

No point of the finger may be deeper than ``indentation_limit`` below the surface (measured
along the skin's normal: :meth:`Scene.normal_depth`); for RTP it may not touch at all before the
final ``rtp_contact_window`` of the path, a transfer neither after its first one; for WPP the
contact point must stay within [-``wpp_max_lift``, ``indentation_limit``] of the surface along the
whole path.

The deepest point per pose is exact, but the normal depth (five height-field lookups a point) is
evaluated only for the points that can be the deepest: the vertical depth ``v`` (one lookup)
and bounds ``s <= factor <= S`` of the slope factor from the raster bound every point's normal
depth to [v s, v S] (v >= 0) or [v S, v s] (v < 0); a point whose upper bound is below the
largest lower bound of its pose cannot be the deepest there (:func:`tactile_depths`). Where the
finger presses, most of its points are not looked up at all (their height above the surface's
bound over the finger's footprint proves them shallower than the contact point).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.safety.clearance_rules import _next_check
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.findings import Findings, first_index
from deepmp_edge.safety.mesh_tier import _collide, _fcl_phantom, _fcl_robot, _placement, _put, _transform
from deepmp_edge.safety.report import IndentationRefusal
from deepmp_edge.safety.robot_geometry import RobotGeometry, robot_geometry
from deepmp_edge.safety.scene import RASTER_RES, Scene, raster_heights
from deepmp_edge.safety.spheres import SPHERE_MARGIN
from deepmp_edge.safety.sphere_tier import TierOne, height_bound

__all__ = ["tactile_depths", "exact_max", "contact_rules"]

#: Half-width of :meth:`Scene.normal_depth`'s central differences, in raster cells.
_STEP_CELLS = 2


def _surface_and_cells(scene: Scene, x: np.ndarray, y: np.ndarray, pad: int | None = None,
                       shape: tuple | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """:meth:`Scene.surface_height` at points (x (P,), y (P,)) (:func:`~deepmp_edge.safety.scene.raster_heights`)
    and, with ``pad`` and ``shape`` (the padded slope rasters of :func:`_slope_bounds`), each
    point's flat cell index there from the same floor index (what ``floor((xy - origin) /
    RASTER_RES) + pad`` clipped to the padded raster gives: the same division, so the same
    index). Returns (heights (P,), cells (P,) or None)."""
    heights, ix, iy = raster_heights(scene, x, y)
    if pad is None:
        return heights, None
    if ix is None:
        return heights, np.zeros(len(x), dtype=np.int64)
    cx = np.minimum(np.maximum(ix + pad, 0), shape[0] - 1)  # off the padded raster: its border
    cy = np.minimum(np.maximum(iy + pad, 0), shape[1] - 1)
    return heights, cx * shape[1] + cy


def _slope_factor(scene: Scene) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`_slope_bounds` without the upper bound: (origin (2,), lower factor, pad)."""
    origin, factor, _, pad = _slope_bounds(scene)
    return origin, factor, pad


@lru_cache(maxsize=4)
def _slope_bounds(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per raster cell, a lower bound of :meth:`Scene.normal_depth`'s slope factor
    1 / sqrt(1 + |grad|^2) for any point whose floor index is that cell: (origin (2,), factor
    (nx + 2 pad, ny + 2 pad), pad). ``surface_height`` in a cell lies between the cell's four
    nodes (the table off the raster); the difference points ``2 * RASTER_RES`` away land in the
    cells 1 to 3 away (floating point), so each gradient component is bounded by the spread of
    those cells' ranges (and from below by how far those ranges stay apart: the upper bound of
    the factor, (nx + 2 pad, ny + 2 pad), 1 where there is none): (origin, lower, upper, pad)."""
    origin, heights = scene._raster
    pad = 2 * _STEP_CELLS + 3
    nx, ny = heights.shape
    th = scene.table_height
    cmax = np.full((nx + 2 * pad, ny + 2 * pad), th)
    cmin = cmax.copy()
    if nx > 1 and ny > 1:
        quad = np.stack([heights[:-1, :-1], heights[1:, :-1], heights[:-1, 1:], heights[1:, 1:]])
        cmax[pad:pad + nx - 1, pad:pad + ny - 1] = quad.max(axis=0)
        cmin[pad:pad + nx - 1, pad:pad + ny - 1] = quad.min(axis=0)

    def window(a: np.ndarray, axis: int, op) -> np.ndarray:  # over index offsets -1, 0, +1
        return op(op(np.roll(a, 1, axis), a), np.roll(a, -1, axis))

    step = _STEP_CELLS * RASTER_RES * 2
    grads, least = [], []
    for axis in (0, 1):
        wmax, wmin = window(cmax, axis, np.maximum), window(cmin, axis, np.minimum)
        plus_max, plus_min = np.roll(wmax, -_STEP_CELLS, axis), np.roll(wmin, -_STEP_CELLS, axis)
        minus_max, minus_min = np.roll(wmax, _STEP_CELLS, axis), np.roll(wmin, _STEP_CELLS, axis)
        grads.append(np.maximum(plus_max - minus_min, minus_max - plus_min) / step)
        # the difference lies in [plus_min - minus_max, plus_max - minus_min]: its size at least
        least.append(np.maximum(np.maximum(plus_min - minus_max, minus_min - plus_max), 0.0) / step)
    factor = 1.0 / np.sqrt(1.0 + grads[0] ** 2 + grads[1] ** 2)
    factor[:3, :] = factor[-3:, :] = 0.0  # np.roll wraps at the border: no bound there
    factor[:, :3] = factor[:, -3:] = 0.0
    factor.setflags(write=False)
    upper = 1.0 / np.sqrt(1.0 + least[0] ** 2 + least[1] ** 2)  # an upper bound of the factor, the same way
    upper[:3, :] = upper[-3:, :] = 1.0
    upper[:, :3] = upper[:, -3:] = 1.0
    upper.setflags(write=False)
    return origin, factor, upper, pad


def tactile_depths(scene: Scene, pts: np.ndarray, far: float | None = None) -> tuple[np.ndarray, ...]:
    """Deepest normal depth per pose and the last point's, for points (K, n, 3): (K,), (K,),
    both exactly :meth:`Scene.normal_depth`'s values (see the module docstring).

    The last point (the contact point) is looked up first; where its normal depth's lower bound
    ``L`` is >= 0 (pressing), a point whose vertical depth's upper bound (the height bound of
    :func:`~deepmp_edge.safety.sphere_tier.height_bound` over the finger's footprint, or the
    table, minus its z) is below ``L`` cannot be the deepest (its normal depth is at most its
    vertical depth when that is >= 0, negative otherwise) and is not looked up at all.

    With ``far`` (m): where every point's upper bound is below ``-far`` (the finger farther than
    that above the skin), the deepest depth is that upper bound instead (below ``-far`` like the
    exact value; the contact point's stays exact), and a third array (K,) says where the deepest
    is exact: :func:`exact_max` makes a maximum over poses exact."""
    k_n, n = pts.shape[:2]
    flat = pts.reshape(-1, 3)
    origin, factor, upper, pad = _slope_bounds(scene)

    def depth_slope(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertical depth (:meth:`Scene.depth`) and the lower and upper bound of each point's
        slope factor (P,), from one floor index per point (:func:`_surface_and_cells`)."""
        h, fi = _surface_and_cells(scene, p[:, 0], p[:, 1], pad, factor.shape)
        return h - p[:, 2], factor.ravel().take(fi), upper.ravel().take(fi)

    last = pts[:, -1]
    v_last, lo_last, hi_last = depth_slope(last)
    low = np.where(v_last >= 0, v_last * lo_last, v_last * hi_last)  # [K] lower bound of the contact point's depth
    hb = height_bound(scene)
    x, y = pts[..., 0], pts[..., 1]  # the finger's footprint, one coordinate at a time (a middle-axis reduction is slow)
    top = np.maximum(hb.max_in(x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)), scene.table_height)  # [K]
    keep = (low[:, None] < 0) | (top[:, None] - pts[..., 2] >= low[:, None])
    keep[:, -1] = True  # every row keeps its contact point (last in the row, row-major order)
    if keep.sum() > 0.5 * keep.size:  # little to skip (hovering): every point, without the gathers
        rows = np.repeat(np.arange(k_n), n)
        last_k = np.zeros((k_n, n), dtype=bool)
        last_k[:, -1] = True
        last_k = last_k.ravel()
        p_k = flat
        v, s_lo, s_hi = depth_slope(flat)  # vertical depth, slope factor bounds
        starts = np.arange(k_n) * n
    else:
        rows, cols = np.nonzero(keep)  # [M], sorted by row
        last_k = cols == n - 1
        others = ~last_k
        p_k = pts[rows, cols]  # [M, 3]
        v, s_lo, s_hi = np.empty(len(rows)), np.empty(len(rows)), np.empty(len(rows))
        v[last_k], s_lo[last_k], s_hi[last_k] = v_last, lo_last, hi_last
        v[others], s_lo[others], s_hi[others] = depth_slope(p_k[others])  # vertical depth, slope factor bounds
        starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])  # [K]: every row has a kept point
    lb = np.where(v >= 0, v * s_lo, v * s_hi)  # the normal depth v * factor lies in [lb, ub]
    ub = np.where(v >= 0, v * s_hi, v * s_lo)
    top_ub = np.maximum.reduceat(ub, starts)  # [K] upper bound of the deepest depth
    far_pose = np.zeros(k_n, dtype=bool) if far is None else top_ub < -far
    need = ((ub >= np.maximum.reduceat(lb, starts)[rows]) & ~far_pose[rows]) | last_k
    depth = np.full(len(rows), -np.inf)
    depth[need] = _normal_depth(scene, p_k[need], v[need])
    deepest = np.maximum.reduceat(depth, starts)
    if far is None:
        return deepest, depth[last_k]
    return np.where(far_pose, top_ub, deepest), depth[last_k], ~far_pose


#: First chunk of poses :func:`exact_max` makes exact: a call costs about 0.7 ms whatever its size
#: up to a few dozen poses, and an RTP reach's early-window maximum took chunks of 8, 16 and 3.
EXACT_CHUNK = 32


def exact_max(scene: Scene, pts: np.ndarray, deepest: np.ndarray, exact: np.ndarray, mask: np.ndarray) -> float:
    """The exact maximum of the deepest depth over the poses in ``mask`` (K,), from
    :func:`tactile_depths` with ``far`` (``deepest`` an upper bound where not ``exact``): poses
    whose bound reaches the largest exact value found are made exact (in place), highest bound
    first (in chunks of ``EXACT_CHUNK``, twice that, ...), until none does (the same maximum
    whatever the chunks: they only decide how many calls it takes)."""
    chunk = EXACT_CHUNK
    while True:
        done = mask & exact
        best = float(deepest[done].max()) if done.any() else -np.inf
        ks = np.flatnonzero(mask & ~exact & (deepest >= best))
        if not len(ks):
            return best
        ks = ks[np.argsort(-deepest[ks], kind="stable")[:chunk]]
        chunk *= 2
        deepest[ks] = tactile_depths(scene, pts[ks])[0]
        exact[ks] = True


def _normal_depth(scene: Scene, p: np.ndarray, vertical: np.ndarray) -> np.ndarray:
    """:meth:`Scene.normal_depth` of points (P, 3) whose vertical depth (P,) is known: the same
    four height lookups (in one call) and the same arithmetic, so the same values."""
    step = 2 * RASTER_RES  # Scene.normal_depth's default difference step
    x, y = p[:, 0], p[:, 1]
    # the points xy + (step, 0), xy - (step, 0), xy + (0, step), xy - (0, step), one coordinate
    # column at a time (y + 0.0 is y: the same coordinates as the (4P, 2) array it replaces)
    h = _surface_and_cells(scene, np.concatenate([x + step, x - step, x, x]),
                           np.concatenate([y, y, y + step, y - step]))[0].reshape(4, -1)
    gx = (h[0] - h[1]) / (2 * step)
    gy = (h[2] - h[3]) / (2 * step)
    return vertical / np.sqrt(1.0 + gx**2 + gy**2)


#: Growths (m, largest first) of the tactile boxes tried before the plain box at an early-touch
#: candidate: the first grown copy that does not collide proves the box that far from the
#: phantom, over the next candidates whose vertices all stay within that of where they were.
TOUCH_LADDER = (0.006, 0.003)


@lru_cache(maxsize=2)
def _grown_tactile(tg: tuple) -> dict:
    """{geometry: [(growth, fcl copy grown by it on every side), ...]} for the tactile boxes (a
    box grown by d holds every point within d of the box; same local pose as the plain box)."""
    import fcl

    geo = robot_geometry()
    out = {}
    for g in tg:
        if geo.boxes[g] is None:
            raise RuntimeError(f"tactile geometry {geo.names[g]}: expected a box")
        out[g] = [(d, (fcl.CollisionObject(fcl.Box(*(2 * (geo.boxes[g] + d)))), geo.box_poses[g])) for d in TOUCH_LADDER]
    return out


def _first_touch(plain, grown: list, local_verts: np.ndarray, at: np.ndarray, phantom) -> int | None:
    """Index of the first of the joint-7 poses ``at`` (m, 4, 4) where fcl finds the plain copy of
    one tactile box touching the phantom, or None. Candidates are taken in order; where a grown
    copy (by d) does not collide, the box is farther than d from the phantom's surface (or, not
    the case here, wholly inside it: its vertices would be below the surface, a touch the caller
    already counted), so the next candidates whose vertices moved less than d are skipped
    (:func:`_next_check`: a rigid motion moves no point of a box more than its farthest vertex)."""
    m = len(at)
    verts = _transform(at, local_verts)  # [m, 8, 3]
    none = np.zeros(m, dtype=bool)
    i = 0
    while i < m:
        tf = _placement(plain, at[i])  # every copy shares the local pose
        spare = 0.0
        for d, copy in grown:
            if not _collide(_put(copy, tf), phantom):
                spare = d
                break
        else:
            if _collide(_put(plain, tf), phantom):
                return i
        i = _next_check(verts, none, i, spare)
    return None


def contact_rules(found: Findings, geo: RobotGeometry, poses: np.ndarray, q: np.ndarray, scene: Scene, tier: TierOne,
                  task: str, config: SafetyConfig) -> np.ndarray:
    """The tactile finger's indentation and contact rules at check poses (K, 8, 4, 4) with joint
    positions q (K, 7); checks and refusals go to ``found`` (stage 3's findings); returns the
    contact gap (K,): minus the deepest finger point's normal depth."""
    groups = np.array(geo.groups)
    plain, _ = _fcl_robot(config.clearance_phantom, config.clearance_phantom_tool)
    phantom = _fcl_phantom(scene)
    tg = np.flatnonzero(groups == "tactile")
    local = np.concatenate([geo.vertices[g] for g in tg] + [geo.contact_point[None]])
    if np.any(np.asarray(geo.joints)[tg] != 7):
        raise RuntimeError("the tactile finger is expected on joint 7")
    pts = _transform(poses[:, 7], local)  # [K, n_t + 1, 3], the contact point last
    # along the skin's normal; exact wherever the finger may be within approach_distance (all
    # that the speed caps and the rules below read), a bound farther up (maxima made exact)
    deepest, cdepth, exact = tactile_depths(scene, pts, far=config.approach_distance)
    everywhere = np.ones(len(deepest), dtype=bool)
    deepest_max = exact_max(scene, pts, deepest, exact, everywhere)
    contact_gap = -deepest
    where = found.where
    k = first_index(deepest > config.indentation_limit)
    found.add("contact.indentation", deepest_max, config.indentation_limit, k is None,
              f"deepest tactile-finger point below the phantom surface (along its normal), m; {where(k)}")
    if k is not None:
        found.refusals.append((IndentationRefusal, f"tactile finger {deepest_max * 1000:.1f} mm below the phantom "
                               f"surface (limit {config.indentation_limit * 1000:.1f} mm) {where(k)}"))
    if task in ("rtp", "transfer"):
        # phase of the contact window: normalised joint-space arc length (time-law free, and
        # what stage 6 recomputes from the 1 kHz samples); a transfer may also touch at its start
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
        early = arc < (1.0 - config.rtp_contact_window) * arc[-1]
        if task == "transfer":
            early &= arc > config.rtp_contact_window * arc[-1]
        touch = early & (deepest > 0)
        # the finger's spheres within the margin of the phantom (bounds up to twice the margin)
        cand = np.flatnonzero(early & ~touch)
        if len(cand):  # tier one at those poses only (its bounds are per pose)
            at = tier.subset(cand, tg)
            cand = cand[np.min([at.phantom(int(g), 2 * SPHERE_MARGIN) for g in tg], axis=0) <= SPHERE_MARGIN]
        firsts = [_first_touch(plain[g], grown[g], geo.vertices[g], poses[cand, 7], phantom) for g in tg
                  for grown in [_grown_tactile(tuple(int(x) for x in tg))]] if len(cand) else []
        hit = [f for f in firsts if f is not None]
        if hit:
            touch[cand[min(hit)]] = True
        k = first_index(touch)
        early_depth = exact_max(scene, pts, deepest, exact, early)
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
        k = first_index(lift > config.wpp_max_lift)
        found.add("contact.wpp_lift", lift.max(), config.wpp_max_lift, k is None,
                  f"highest contact point above the surface along the path, m; {where(k)}")
        if k is not None:
            found.refusals.append((IndentationRefusal, f"contact point lifts {lift.max() * 1000:.1f} mm off the surface "
                                   f"(limit {config.wpp_max_lift * 1000:.0f} mm) {where(k)}"))
    return contact_gap
