"""The last gate before a motor: judge a plan FILE against the robot's own limits and config.

:func:`gate_plan_file` is what ``deepmp-edge verify-plan`` runs on the robot PC. It never trusts
what the file says about itself:

1. bounds first: the file size (before reading), then the point count and every segment's
   duration (``SafetyConfig.max_plan_bytes``, ``max_plan_points``, ``max_duration``);
2. the config: the file is judged by the config it is given (the installed defaults or an
   explicit one), never by the one it records; a recorded config LOOSER than the judging one in
   any safety-relevant field (:data:`LOOSER_IF_LARGER`, :data:`LOOSER_IF_SMALLER`) is refused
   with the difference named (a plan made under relaxed margins is not re-labelled safe);
3. the written derivatives: velocities and accelerations must agree with the central finite
   differences of positions and velocities within ``derivative_tolerance`` x Franka's limit,
   lie within Franka's limits, and be zero at both ends (a controller may use them as
   feed-forward, so a file with zeros or x10 values is refused even if its positions are fine);
4. stage 6 (:func:`deepmp_edge.safety.verify.verify_plan`, independent of the planner) on every
   segment from its recorded start (an exam: segment by segment), in the given scene;
5. the task, when the file declares one (:func:`deepmp_edge.safety.task.plan_file_checks`: the
   contact reaches its goal, wedges stay on their line, an exam holds its wedges), in the scene
   of the depth image; with ``table_only`` they cannot be checked, and the notes say so.

The scene is the depth image read by the one loader ``plan`` uses
(:func:`deepmp_edge.io.inputs.read_depth`), or the table alone when the caller explicitly asked
for it (``table_only``): the report then says that no phantom rule was checked.

Every check lands in one :class:`~deepmp_edge.safety.report.SafetyReport` (names ``gate.*``,
``verify.*``, ``segNN.verify.*``); the first failure is its ``reason``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.core.errors import InputError
from deepmp_edge.core.joints import CONTROL_RATE_HZ, N_JOINTS
from deepmp_edge.core.robot import load_panda
from deepmp_edge.core.validate import as_array
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.plan_bag import bag_bytes
from deepmp_edge.safety.plan_io import PlanArrays, plan_arrays, plan_metadata, read_plan
from deepmp_edge.safety.report import PlanRefused, SafetyReport
from deepmp_edge.safety.scene import Scene
from deepmp_edge.safety.skin import ContactSkin
from deepmp_edge.safety.task import plan_file_checks
from deepmp_edge.safety.verify import verify_plan

__all__ = [
    "GateRefused", "GateResult", "gate_plan_file", "looser_fields", "derivative_checks",
    "LOOSER_IF_LARGER", "LOOSER_IF_SMALLER", "TABLE_ONLY_NOTE",
]

#: Recorded values above the judging config's are looser (limits, caps, tolerances, steps).
LOOSER_IF_LARGER = (
    "max_projection_correction", "max_start_deviation", "check_step", "indentation_limit", "wpp_max_lift",
    "rtp_contact_window", "velocity_scale", "acceleration_scale", "free_speed", "approach_speed",
    "speed_cap_factor", "max_duration", "start_tolerance", "verify_step",
    "task_goal_tolerance", "task_end_tolerance", "task_lateral_tolerance",
    "rehearsal_force_limit", "contact_normal_stiffness", "contact_force_saturation",
)
#: Recorded values below the judging config's are looser (margins, clearances, slow zone).
LOOSER_IF_SMALLER = (
    "position_margin", "clearance_table", "clearance_table_tool", "clearance_phantom", "clearance_phantom_tool",
    "approach_distance", "task_indentation_min", "task_contact_fraction", "task_min_length_fraction",
    "task_min_wedge_separation", "contact_mode_distance",
)
#: Fields that do not loosen a plan (solver settings, and the gate's own bounds, applied here).
NEUTRAL = ("projection_grid", "prior_std", "retime_grid", "filter_window", "retime_attempts",
           "max_plan_points", "max_plan_bytes", "derivative_tolerance", "contact_normal_damping",
           "contact_feedforward")

TABLE_ONLY_NOTE = ("table only (--table-only): no depth given, so phantom clearance, indentation and the "
                   "contact rules were NOT checked")

TASK_NOT_CHECKED = "task rules NOT checked: {why}"
_DEFAULT = object()

#: Written velocity / acceleration at the first and last point must be at most this (rad/s, rad/s^2).
END_VELOCITY, END_ACCELERATION = 1e-3, 0.5


class GateRefused(PlanRefused):
    """``verify-plan`` refused a plan file (exit 3); ``report`` holds every check made."""

    stage = "gate"


@dataclass
class GateResult:
    """What the gate found: the report (``passed``, ``reason``) and notes for the operator."""

    report: SafetyReport
    notes: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.report.passed)


def looser_fields(recorded: dict, judge: SafetyConfig) -> list[str]:
    """Safety-relevant fields where ``recorded`` is looser than ``judge`` (or cannot be compared).

    Returns one phrase per field, e.g. ``"indentation_limit 0.03 > 0.008"``; empty when the
    recorded config is at least as strict everywhere.
    """
    if not isinstance(recorded, dict):
        return ["the file records no config"]
    known = {f.name for f in fields(SafetyConfig)}
    out = [f"unknown field {k!r}" for k in sorted(set(recorded) - known)]
    for name in LOOSER_IF_LARGER + LOOSER_IF_SMALLER:
        if name not in recorded:
            out.append(f"{name} not recorded")
            continue
        v, ref = recorded[name], getattr(judge, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            out.append(f"{name} {v!r} is not a number")
        elif name in LOOSER_IF_LARGER and v > ref * (1 + 1e-12):
            out.append(f"{name} {v:g} > {ref:g}")
        elif name in LOOSER_IF_SMALLER and v < ref * (1 - 1e-12):
            out.append(f"{name} {v:g} < {ref:g}")
    return out


def derivative_checks(arr: PlanArrays, tolerance: float) -> list[tuple[str, float, float, bool, str]]:
    """Consistency and limits of the written velocities and accelerations of one trajectory.

    Parameters
    ----------
    arr : PlanArrays, t (K,), q, qd, qdd (K, 7), sampled at 1 kHz
    tolerance : fraction of Franka's limits allowed between written and finite-difference values

    Returns
    -------
    list of (name, value, limit, passed, detail), ratios to the limits where so stated.
    """
    lim = load_panda().limits
    dt = 1.0 / CONTROL_RATE_HZ
    q, qd, qdd = arr.q, arr.qd, arr.qdd
    fd_v = (q[2:] - q[:-2]) / (2 * dt)
    fd_a = (qd[2:] - qd[:-2]) / (2 * dt)
    ev = float(np.max(np.abs(fd_v - qd[1:-1]) / lim.velocity))
    ea = float(np.max(np.abs(fd_a - qdd[1:-1]) / lim.acceleration))
    rv = float(np.max(np.abs(qd) / lim.velocity))
    ra = float(np.max(np.abs(qdd) / lim.acceleration))
    end_v = float(max(np.abs(qd[0]).max(), np.abs(qd[-1]).max()))
    end_a = float(max(np.abs(qdd[0]).max(), np.abs(qdd[-1]).max()))
    return [
        ("velocity_consistency", ev, tolerance, ev <= tolerance,
         "max |written qd - central difference of q| / Franka velocity limit"),
        ("acceleration_consistency", ea, tolerance, ea <= tolerance,
         "max |written qdd - central difference of qd| / Franka acceleration limit"),
        ("written_velocity_ratio", rv, 1.0, rv <= 1.0, "max |written qd| / Franka velocity limit"),
        ("written_acceleration_ratio", ra, 1.0, ra <= 1.0, "max |written qdd| / Franka acceleration limit"),
        ("written_end_velocity", end_v, END_VELOCITY, end_v <= END_VELOCITY, "max |written qd| at both ends, rad/s"),
        ("written_end_acceleration", end_a, END_ACCELERATION, end_a <= END_ACCELERATION,
         "max |written qdd| at both ends, rad/s^2"),
    ]


def _segments(meta: dict, n_points: int) -> list[tuple[str, int, int, list]]:
    """(task, first index, last index, recorded start state) of every segment of a file."""
    rep = meta["safety_report"]
    if rep["task"] == "exam":
        return [(s["safety_report"]["task"], s["start_index"], s["end_index"], s["safety_report"]["start_state"])
                for s in meta["segments"]]
    return [(rep["task"], 0, n_points - 1, rep.get("start_state", []))]


def _task_checks(config: SafetyConfig, skin: ContactSkin | None = None) -> Callable:
    """The task rules of :mod:`deepmp_edge.safety.task` as ``f(metadata, arrays, scene)``, on
    ``skin`` when given (:mod:`deepmp_edge.safety.skin`: the skin the planner judged its
    contacts on, rebuilt from the same depth), else on the scene."""

    def run(meta: dict, arr: PlanArrays, scene: Scene) -> list:
        on = skin if skin is not None and skin.scene is scene else scene
        return [(c.name, c.value, c.limit, c.passed, c.detail) for c in plan_file_checks(meta, arr.q, on, config)]

    return run


def gate_plan_file(
    path: str | Path,  # a JSON plan file or a rosbag2 plan folder
    scene: Scene | None,
    config: SafetyConfig | None = None,
    start_state: np.ndarray | None = None,
    task_check: Callable[[dict, PlanArrays, Scene], list] | None = _DEFAULT,  # type: ignore[assignment]
    skin: ContactSkin | None = None,
) -> GateResult:
    """Judge a plan file (module docstring); never raises for a failed check.

    Parameters
    ----------
    path : plan file
    scene : Scene from the depth image, or None for the table alone (stated in the notes)
    config : the judging config (default: the installed ``safety/defaults.json``)
    start_state : array (7,), the robot's measured joints; q(0) must match it (optional)
    task_check : called as ``task_check(metadata, arrays, scene)`` when the file declares a
        task; returns a list of (name, value, limit, passed, detail). Default: the rules of
        :mod:`deepmp_edge.safety.task`; None skips them (stated in the notes).
    skin : the contact skin of ``scene`` (:func:`deepmp_edge.safety.skin.contact_skin_from_depth`)
        the default task rules judge contacts on; None: the scene itself

    Returns
    -------
    GateResult; ``result.passed`` False with ``report.reason`` on the first failed check.

    Raises
    ------
    InputError : the file is missing or malformed (not a plan)
    """
    cfg = config if config is not None else SafetyConfig.load()
    if task_check is _DEFAULT:
        task_check = _task_checks(cfg, skin)
    p = Path(path)
    notes: list[str] = []
    table_only = scene is None
    if scene is None:
        scene = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), source="table only")
        notes.append(TABLE_ONLY_NOTE)
    if not p.is_file() and not p.is_dir():
        raise InputError(f"plan file not found: {p}")
    if p.is_dir():  # a rosbag2 plan
        size = bag_bytes(p)
    else:
        size = p.stat().st_size
    report = SafetyReport("unknown", cfg.to_dict(), [])
    res = GateResult(report, notes)
    first: list[str] = []

    def check(name: str, value: float, limit: float, ok: bool, detail: str = "") -> bool:
        report.add(name, value, limit, ok, detail)
        if not ok and not first:
            first.append(f"{name} {value:.4g} vs limit {limit:.4g}" + (f" ({detail})" if detail else ""))
        return ok

    def done() -> GateResult:
        report.passed = not first
        report.reason = f"gate: {first[0]}" if first else None
        return res

    if not check("gate.file_bytes", size, cfg.max_plan_bytes, size <= cfg.max_plan_bytes, "plan file size, bytes"):
        return done()
    d = read_plan(p)
    meta = plan_metadata(d)
    rec = meta["safety_report"]
    report.task = rec["task"]
    arr = plan_arrays(d)
    n = len(arr.t)
    if not check("gate.points", n, cfg.max_plan_points, n <= cfg.max_plan_points, "points in the file"):
        return done()
    segs = _segments(meta, n)
    longest = max(float(arr.t[b] - arr.t[a]) for _, a, b, _ in segs)
    if not check("gate.duration", longest, cfg.max_duration, longest <= cfg.max_duration, "longest segment, s"):
        return done()
    recorded = [rec.get("config")]
    if rec["task"] == "exam":
        recorded += [s["safety_report"].get("config") for s in meta["segments"]]
    diffs = sorted({x for r in recorded for x in looser_fields(r, cfg)})
    check("gate.recorded_config", float(len(diffs)), 0.0, not diffs,
          "recorded config looser than the judging one: " + "; ".join(diffs) if diffs else
          "recorded config at least as strict as the judging one")
    verdicts = [rec.get("passed")] + ([sg["safety_report"].get("passed") for sg in meta["segments"]]
                                      if rec["task"] == "exam" else [])
    check("gate.recorded_verdict", float(sum(v is not True for v in verdicts)), 0.0, all(v is True for v in verdicts),
          "segments whose recorded safety report is not a pass")
    for name, value, limit, ok, detail in derivative_checks(arr, cfg.derivative_tolerance):
        check(f"gate.{name}", value, limit, ok, detail)
    if start_state is not None:
        s0 = as_array("start_state", start_state, shape=(N_JOINTS,))
        gap = float(np.max(np.abs(arr.q[0] - s0)))
        check("gate.measured_start", gap, cfg.start_tolerance, gap <= cfg.start_tolerance,
              "max |q(0) - the robot's measured state|, rad")
    for k, (task, a, b, start) in enumerate(segs):
        prefix = f"seg{k:02d}." if len(segs) > 1 else ""
        part = SafetyReport(task, cfg.to_dict(), list(start))
        t = arr.t[a : b + 1]
        numeric = isinstance(start, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in start)
        s0 = np.asarray(start, dtype=float) if numeric else np.zeros(0)
        if s0.shape != (N_JOINTS,) or not np.all(np.isfinite(s0)) or b - a < 3:
            check(prefix + "gate.segment", 1.0, 0.0, False, "a segment needs >= 4 points and a 7-joint start_state")
            continue
        try:
            verify_plan((t - t[0], arr.q[a : b + 1]), scene, task, cfg, s0, part)
        except PlanRefused:
            pass  # the failed checks are in ``part``
        for c in part.checks:
            check(prefix + c.name, c.value, c.limit, c.passed, c.detail)
    if meta.get("task") is not None:
        if table_only:
            notes.append(TASK_NOT_CHECKED.format(why="no depth, so no skin to measure the task against"))
        elif task_check is None:
            notes.append(TASK_NOT_CHECKED.format(why="the task rules (deepmp_edge.safety.task) are not available"))
        else:
            for name, value, limit, ok, detail in task_check(meta, arr, scene):
                check(name, value, limit, ok, detail)
    return done()
