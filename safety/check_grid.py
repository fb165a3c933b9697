"""Stage 3's check poses: the phases at which the ProMP curve is checked, posed in one FK pass.

Every trajectory sample, plus intermediate phases so that no point of any link moves more
than ``check_step`` between two checks (``check_step * CONTACT_STEP_FRACTION`` where the tactile
finger is within ``approach_distance`` of the phantom). The bound for the segment between two
samples is sum_j TV_j * R_j, with TV_j the joint's total variation over the segment (on a
``FINE``-times finer phase grid) and R_j the largest distance from joint j's axis to any
vertex of the links it moves (a point turning about an axis moves at most the angle times its
distance to the axis; measured at both ends, plus the step as slack). Between two checks the
clearances of stage 3 then hold up to that step.

Why this grid: stage 6 verifies the 1 kHz plan with every clearance reduced by ``check_step``,
what stage 3 guarantees between its checks; near the phantom the contact rules (indentation,
early touch, lift) are held to ``check_step * CONTACT_STEP_FRACTION`` (1 mm by default). The
grid is as coarse as those guarantees allow under the bound: the axis distance (not the
distance to the joint's origin) cut the exam's check poses by 14 % at the same guarantee.

The clearance rules (table, phantom, self-collision: every link but the tactile finger's contact
rules) only need ``check_step``: stage 6's margins take exactly that off. They are checked at a
subset of the check poses (:func:`clearance_poses`: no point moves more than ``check_step``
between two of its poses, by the same travel bound), not at the fivefold denser poses the
contact rules need near the phantom. On an exam (the bench frame's 16 calls) that is about a
third of the poses for the clearance rules; the contact rules and the poses, phases and gaps
handed to stages 4-6 are unchanged.
"""

from __future__ import annotations

from bisect import bisect_right
from functools import lru_cache

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig

from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.robot_geometry import RobotGeometry
from deepmp_edge.safety.robot_geometry import joint_poses as _batched_joint_poses
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.sphere_tier import posed_centres

__all__ = ["FINE", "CONTACT_STEP_FRACTION", "check_grid", "clearance_poses"]

#: Subdivision of each trajectory segment used to measure joint total variation.
FINE = 4
#: Check step near the phantom, as a fraction of ``check_step``.
CONTACT_STEP_FRACTION = 0.2


@lru_cache(maxsize=2)
def _spheres(geo: RobotGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Bounding sphere of each geometry in its joint frame: centres (G, 3), radii (G,)."""
    c = np.array([0.5 * (v.min(axis=0) + v.max(axis=0)) for v in geo.vertices])
    r = np.array([np.linalg.norm(v - ci, axis=1).max() for v, ci in zip(geo.vertices, c)])
    return c, r



def _select_phases(
    weights: np.ndarray, cfg: ProMPConfig, geo: RobotGeometry, scene: Scene, config: SafetyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample phases (T,), their q (T, 7) and joint poses (T, 8, 4, 4), the intermediate
    phases (E,) the displacement bound asks for, and the bound between consecutive check poses
    in phase order (T + E - 1,)."""
    t = cfg.n_samples
    fine = np.linspace(0.0, 1.0, FINE * (t - 1) + 1)
    # the fine grid's basis is built once per config (cached), only the weights change per plan
    qf = promp.basis_on_grid(cfg, len(fine)) @ np.asarray(weights, dtype=float).reshape(cfg.n_joints, cfg.n_basis).T
    zs = fine[::FINE]
    poses = _batched_joint_poses(qf[::FINE])  # [T, 8, 4, 4]
    # distance from joint j's axis to the farthest point it moves, via bounding spheres
    centres, radii = _spheres(geo)
    pc = posed_centres(centres, np.asarray(geo.joints), poses)  # [T, G, 3] sphere centres in the world
    radius = np.zeros((t, 7))
    for j in range(1, 8):
        moved = geo.joints >= j
        rel = pc[:, moved] - poses[:, j, None, :3, 3]  # [T, n, 3] from joint j's origin
        axis = poses[:, j, None, :3, 2]  # joint j turns about its frame's z axis (all RZ)
        along = rel[..., 0] * axis[..., 0] + rel[..., 1] * axis[..., 1] + rel[..., 2] * axis[..., 2]  # 3-term sums
        rel = rel - along[..., None] * axis  # from joint j's axis
        d = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2 + rel[..., 2] ** 2) + radii[moved]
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
    inner = n_sub - 1  # phases inserted per segment: k / n for k = 1 .. n - 1
    k = np.arange(int(inner.sum())) - np.repeat(np.cumsum(inner) - inner, inner) + 1
    frac = k / np.repeat(n_sub, inner)
    extra = zs[seg] + frac / (t - 1)
    return zs, qf[::FINE], poses, extra, np.repeat(bound / n_sub, n_sub)


def check_grid(weights: np.ndarray, cfg: ProMPConfig, geo: RobotGeometry, scene: Scene,
               config: SafetyConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The check poses of the ProMP curve of ``weights``: phases (K,) sorted with 0 and 1, their
    q (K, 7), joint poses (K, 8, 4, 4), and ``travel`` (K,): a bound on how far any robot point
    moves from the first check pose to each (cumulative), so that no point moves more than
    ``travel[b] - travel[a]`` between poses a < b (a distance measured at a holds at b up to
    that). One FK pass: the sample poses are posed once, only the inserted phases are added."""
    zs, qs, ps, extra, moves = _select_phases(weights, cfg, geo, scene, config)
    qe = promp.weights_to_trajectory(weights, cfg, z=extra) if len(extra) else np.zeros((0, qs.shape[1]))
    order = np.argsort(np.concatenate([zs, extra]), kind="stable")
    phases = np.concatenate([zs, extra])[order]
    q = np.concatenate([qs, qe])[order]
    at = np.empty_like(order)  # where each sample / inserted pose goes: written once, not joined then sorted
    at[order] = np.arange(len(order))
    poses = np.empty((len(order),) + ps.shape[1:])  # [K, 8, 4, 4]
    poses[at[:len(zs)]] = ps
    poses[at[len(zs):]] = _batched_joint_poses(qe)
    return phases, q, poses, np.concatenate([[0.0], np.cumsum(moves)])


def clearance_poses(travel: np.ndarray, step: float) -> np.ndarray:
    """Indices (S,) of the check poses the clearance rules (table, phantom, self-collision) are
    checked at: the first and the last, and between them as few as ``travel`` (K,), from
    :func:`check_grid`, allows so that no point moves more than ``step`` between two chosen
    poses (greedy: from each chosen pose the farthest one within ``step``; where two
    consecutive check poses are already farther apart, both are kept, so the bound is never
    worse than the whole grid's). The contact rules keep every check pose."""
    k_n = len(travel)
    if k_n <= 2:
        return np.arange(k_n)
    tr = np.asarray(travel, dtype=float).tolist()  # bisect on a list: a few hundred steps in microseconds
    out = [0]
    i = 0
    while i < k_n - 1:
        i = max(bisect_right(tr, tr[i] + step) - 1, i + 1)
        out.append(i)
    return np.array(out, dtype=np.int64)
