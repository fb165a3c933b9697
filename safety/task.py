"""Task checks: a safe plan must also do its job, and the last gate re-checks that it does.

The safety stage proves a trajectory harmless; these checks prove it palpates. They read only
the joint trajectory, the scene (from the depth image) and the segment's declared goal, so
``verify-plan`` repeats them from a plan file and a depth image with no model and no camera
image. Every threshold is in :class:`~deepmp_edge.safety.SafetyConfig` (``task_*``,
``indentation_limit``).

=========================  =====================================================================
check                      passes when
=========================  =====================================================================
task.rtp.goal_distance     the final contact point is within ``task_goal_tolerance`` of the goal
task.rtp.contact_depth     the final contact is in the skin: ``task_indentation_min`` to
                           ``indentation_limit`` deep along the normal
task.wpp.start_distance    the wedge starts within ``task_goal_tolerance`` of the nipple contact
task.wpp.end_distance      it ends within ``task_end_tolerance`` of its target contact
task.wpp.contact_fraction  at least ``task_contact_fraction`` of its length is in contact
task.wpp.length_fraction   it covers ``task_min_length_fraction`` of the nipple-to-target line
task.wpp.lateral           it stays within ``task_lateral_tolerance`` of that line (plan view)
exam.wedges                an exam holds every wedge path (unless partial exams are allowed)
exam.separation            any two wedges point at least ``task_min_wedge_separation`` apart
=========================  =====================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.core.validate import as_array
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import Check, PlanRefused, SafetyReport
from deepmp_edge.safety.scene import Scene

__all__ = ["TaskGoal", "TaskRefusal", "task_checks", "exam_checks", "coverage", "require", "plan_file_checks",
           "CHECK_STRIDE"]

#: Every CHECK_STRIDE-th sample of a 1 kHz plan is checked (the contact moves < 0.3 mm in 10 ms
#: at the 30 mm/s contact-speed cap).
CHECK_STRIDE = 10


class TaskRefusal(PlanRefused):
    """A safe plan that does not do its task (misses the nipple, lifts off, leaves its wedge)."""

    stage = "task"


@dataclass(frozen=True)
class TaskGoal:
    """What a segment must achieve, as written in the plan file.

    Attributes
    ----------
    task : 'rtp' or 'wpp'
    goal : array (3,), base frame: the contact target at the end (the nipple pressed into the
        skin for RTP, the wedge's end on the skin for WPP)
    start : array (3,) or None: WPP only, the nipple contact where the wedge starts
    """

    task: str
    goal: np.ndarray
    start: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.task not in ("rtp", "wpp"):
            raise ValueError(f"task: expected 'rtp' or 'wpp', got {self.task!r}")
        object.__setattr__(self, "goal", as_array("goal", self.goal, shape=(3,)))
        if self.task == "wpp":
            object.__setattr__(self, "start", as_array("start", self.start, shape=(3,)))

    @property
    def direction(self) -> float:
        """WPP: plan-view direction of the wedge (start to goal), rad."""
        d = self.goal[:2] - self.start[:2]
        return float(np.arctan2(d[1], d[0]))

    def to_dict(self) -> dict:
        return {"task": self.task, "goal": self.goal.tolist(),
                "start": None if self.start is None else self.start.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "TaskGoal":
        if not isinstance(d, dict) or "task" not in d or "goal" not in d:
            raise ValueError("task goal: expected an object with 'task' and 'goal'")
        return cls(task=d["task"], goal=np.asarray(d["goal"], dtype=float),
                   start=None if d.get("start") is None else np.asarray(d["start"], dtype=float))


def _contact_depth(scene: Scene, p: np.ndarray) -> np.ndarray:
    """Depth of points (P, 3) into the skin along its normal, metres (negative above it); the
    skin is ``scene``'s, or a :class:`deepmp_edge.safety.skin.ContactSkin`'s (anything with
    ``normal_depth``: the planner and the plan-file gate pass the contact skin)."""
    return np.asarray(scene.normal_depth(p), dtype=float)


def task_checks(q: np.ndarray, scene: Scene, goal: TaskGoal, config: SafetyConfig) -> list[Check]:
    """The checks of one segment's task on its joint trajectory ``q`` (K, 7); ``scene``: a Scene
    or the :class:`~deepmp_edge.safety.skin.ContactSkin` of one (contacts are judged on it)."""
    q = as_array("q", q, shape=(None, 7))
    idx = unique_sorted(np.r_[np.arange(0, len(q), CHECK_STRIDE), len(q) - 1])
    p = forward_kinematics(q[idx])[0]  # [P, 3]
    lo, hi = config.task_indentation_min, config.indentation_limit
    if goal.task == "rtp":
        dist = float(np.linalg.norm(p[-1] - goal.goal))
        depth = float(_contact_depth(scene, p[-1:])[0])
        return [
            Check("task.rtp.goal_distance", dist, config.task_goal_tolerance, dist <= config.task_goal_tolerance,
                  "m, final contact point to the goal (the measured nipple pressed into the skin); maximum"),
            Check("task.rtp.contact_depth", depth, lo, bool(lo <= depth <= hi),
                  f"m, final contact depth along the skin normal; minimum (and at most {hi:g})"),
        ]
    checks = []
    d0 = float(np.linalg.norm(p[0] - goal.start))
    checks.append(Check("task.wpp.start_distance", d0, config.task_goal_tolerance, d0 <= config.task_goal_tolerance,
                        "m, first contact point to the nipple contact; maximum"))
    d1 = float(np.linalg.norm(p[-1] - goal.goal))
    checks.append(Check("task.wpp.end_distance", d1, config.task_end_tolerance, d1 <= config.task_end_tolerance,
                        "m, final contact point to the wedge's target on the skin; maximum"))
    depth = _contact_depth(scene, p)
    touching = (depth >= lo) & (depth <= hi)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)  # [P-1]
    length = float(seg.sum())
    frac = float((seg * (touching[1:] & touching[:-1])).sum() / length) if length > 0 else 0.0
    checks.append(Check("task.wpp.contact_fraction", frac, config.task_contact_fraction,
                        frac >= config.task_contact_fraction,
                        f"share of the path length {lo * 1e3:g}-{hi * 1e3:g} mm deep along the normal; minimum"))
    chord = goal.goal[:2] - goal.start[:2]
    c_len = float(np.linalg.norm(chord))
    d = chord / c_len if c_len > 0 else np.array([1.0, 0.0])
    rel = p[:, :2] - goal.start[:2]
    along = float(rel[-1] @ d) / c_len if c_len > 0 else 0.0
    checks.append(Check("task.wpp.length_fraction", along, config.task_min_length_fraction,
                        along >= config.task_min_length_fraction,
                        f"progress along the nipple-to-target line ({c_len * 1e3:.0f} mm); minimum"))
    lateral = float(np.max(np.abs(rel @ np.array([-d[1], d[0]]))))
    checks.append(Check("task.wpp.lateral", lateral, config.task_lateral_tolerance,
                        lateral <= config.task_lateral_tolerance,
                        "m, largest plan-view distance from the nipple-to-target line; maximum"))
    return checks


def exam_checks(wedges: list[TaskGoal], expected: int, config: SafetyConfig, allow_partial: bool = False) -> list[Check]:
    """The exam's own checks: every wedge in (unless ``allow_partial``), directions distinct."""
    n = len(wedges)
    checks = [Check("exam.wedges", float(n), float(expected), allow_partial or n >= expected,
                    "wedge paths in the plan; minimum" + (" (partial exam allowed)" if allow_partial else ""))]
    ang = np.array([w.direction for w in wedges])
    if n >= 2:
        diff = np.abs(np.angle(np.exp(1j * (ang[:, None] - ang[None, :]))))
        sep = float(diff[np.triu_indices(n, 1)].min())
    else:
        sep = float(np.pi)
    checks.append(Check("exam.separation", sep, config.task_min_wedge_separation,
                        sep >= config.task_min_wedge_separation,
                        "rad, smallest angle between two wedges' directions; minimum"))
    return checks


def coverage(paths: list[np.ndarray], scene: Scene, radius: float = 0.010, step: float = 0.003,
             min_height: float = 0.005) -> float:
    """Share of the phantom's skin within ``radius`` (plan view) of a palpated path.

    Parameters
    ----------
    paths : list of arrays (P_i, 3), contact points in contact with the skin
    scene : Scene (its footprint: where the skin is ``min_height`` above the table)
    """
    if not scene.has_phantom:
        return 0.0
    lo, hi = scene.phantom_bounds
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    skin = xy[scene.surface_height(xy) - scene.table_height > min_height]
    if len(skin) == 0 or not paths:
        return 0.0
    pts = np.concatenate([np.asarray(p)[:, :2] for p in paths])[::2]
    near = np.zeros(len(skin), dtype=bool)
    for chunk in np.array_split(np.arange(len(pts)), max(1, len(pts) // 256)):
        d2 = ((skin[:, None, :] - pts[None, chunk, :]) ** 2).sum(axis=2)
        near |= (d2 <= radius**2).any(axis=1)
    return float(near.mean())


def require(checks: list[Check], report: SafetyReport) -> None:
    """Add ``checks`` to ``report``; raise :class:`TaskRefusal` naming the first failed one."""
    for c in checks:
        report.add(c.name, c.value, c.limit, c.passed, c.detail)
    failed = [c for c in checks if not c.passed]
    if failed:
        c = failed[0]
        more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
        raise TaskRefusal(f"task not achieved: {c.name} = {c.value:.4g} against {c.limit:.4g} ({c.detail}){more}",
                          report)


def plan_file_checks(meta: dict, q: np.ndarray, scene: Scene | None, config: SafetyConfig) -> list[Check]:
    """Every task check of a plan file, re-done from its joint trajectory and a scene.

    Parameters
    ----------
    meta : the plan file's metadata: ``task`` and ``task_goal`` of a single segment, or for an
        exam its ``segments`` (each with ``task``, ``task_goal``, ``start_index``, ``end_index``)
        and ``exam`` (``allow_partial``, ``expected_wedges``)
    q : array (K, 7), the file's positions
    scene : the scene of the depth image (None: nothing can be checked, an empty list)

    Returns
    -------
    list of Check, named ``segNN.task.*`` for an exam's segments, ``exam.*`` for the exam's own
    """
    if scene is None:
        return []
    q = as_array("q", q, shape=(None, 7))
    if meta.get("task") == "exam":
        segs = [(s, int(s["start_index"]), int(s["end_index"])) for s in meta.get("segments", [])]
    else:
        segs = [(meta, 0, len(q) - 1)]
    checks: list[Check] = []
    wedges: list[TaskGoal] = []
    for k, (seg, a, b) in enumerate(segs):
        if seg.get("task") not in ("rtp", "wpp"):
            continue
        if seg.get("task_goal") is None:
            checks.append(Check(f"seg{k:02d}.task.declared" if len(segs) > 1 else "task.declared", 0.0, 1.0, False,
                                f"a {seg['task']} segment without a task goal cannot be checked"))
            continue
        goal = TaskGoal.from_dict(seg["task_goal"])
        prefix = f"seg{k:02d}." if meta.get("task") == "exam" else ""
        for c in task_checks(q[a : b + 1], scene, goal, config):
            checks.append(Check(prefix + c.name, c.value, c.limit, c.passed, c.detail))
        if goal.task == "wpp":
            wedges.append(goal)
    if meta.get("task") == "exam":
        info = meta.get("exam") or {}
        checks += exam_checks(wedges, int(info.get("expected_wedges", 7)), config,
                              bool(info.get("allow_partial", False)))
    return checks
