"""Rehearse before touching: execute a plan in MuJoCo against a soft phantom and measure the force.

Optional: needs the ``sim`` extra (``pip install 'deepmp-edge[sim]'``, i.e. ``mujoco``); nothing
here imports mujoco until a rehearsal runs, and ``plan`` never needs it.

Public API::

    from deepmp_edge.rehearsal import rehearse_plan, RehearsalConfig, RehearsalRefusal

    report = rehearse_plan("plan.json", depth=depth)        # raises RehearsalRefusal (exit 3)
    report = rehearse_plan(safe_plan, scene=scene, sweep=True, raise_on_fail=False)

As the seventh stage of ``plan --rehearse`` (in the CLI layer: planning may not import
rehearsal), after the planner returns ``plans`` and before the file is written::

    from deepmp_edge.planning.plan_file import concatenate
    from deepmp_edge.rehearsal import rehearse_plan

    timeline, segs = concatenate(plans) if len(plans) > 1 else (plans[0].safe, None)
    rehearse_plan(timeline, scene=scene, segments=segs)   # RehearsalRefusal -> exit 3, no file

The scene is built from the depth image by :func:`deepmp_edge.safety.scene_from_depth` (camera:
the D435i at the home pose, as `plan` and `verify-plan` read it) or passed in. See :mod:`.config` for the silicone
model and the acceptance rules, :mod:`.model` for the MuJoCo scene, :mod:`.run` for the
controller and the measurements, :mod:`.plan` for how plan files are read.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from deepmp_edge import safety
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.errors import InputError
from deepmp_edge.io.inputs import check_depth, read_depth
from deepmp_edge.rehearsal.config import SILICONES, RehearsalConfig, patch_stiffness, silicone_modulus
from deepmp_edge.rehearsal.control import schedule, simulate_many
from deepmp_edge.rehearsal.model import build_model, require_mujoco
from deepmp_edge.rehearsal.plan import PlanTimeline, Segment, load_plan, plan_timeline
from deepmp_edge.rehearsal.run import (
    RULES,
    ContactRefusal,
    PatchForceRefusal,
    RehearsalRefusal,
    RehearsalReport,
    TorqueRefusal,
    TrackingRefusal,
    evaluate,
)

__all__ = [
    "RULES",
    "SILICONES",
    "SWEEP_OFFSETS",
    "SWEEP_STIFFNESS",
    "ContactRefusal",
    "PatchForceRefusal",
    "PlanTimeline",
    "RehearsalConfig",
    "RehearsalRefusal",
    "RehearsalReport",
    "Segment",
    "TorqueRefusal",
    "TrackingRefusal",
    "as_timeline",
    "load_plan",
    "plan_timeline",
    "rehearse_plan",
    "scene_for_depth",
]

#: Robustness sweep: stiffness factors on the silicone's modulus and skin offsets (m).
SWEEP_STIFFNESS = (0.5, 1.0, 2.0)
SWEEP_OFFSETS = (-0.003, 0.0, 0.003)


def as_timeline(plan, segments: list | None = None) -> PlanTimeline:
    """A :class:`PlanTimeline` from a plan file path, a ``read_plan`` dict, a timeline, or any
    object with ``t`` (K,), ``q`` and ``qd`` (K, 7) (e.g. a ``safety.SafePlan``).

    ``segments`` (list of dicts with ``start_index``, ``end_index`` and ``task``, as an exam plan
    file records them) splits an object's samples into segments.
    """
    if isinstance(plan, PlanTimeline):
        return plan
    if isinstance(plan, (str, Path)):
        return load_plan(plan)
    if isinstance(plan, dict):
        return plan_timeline(plan)
    try:
        t, q, qd = (np.asarray(getattr(plan, k), dtype=float) for k in ("t", "q", "qd"))
    except AttributeError:
        raise InputError(f"plan: expected a plan file, a plan dict or an object with t, q, qd, got {type(plan).__name__}") from None
    if t.ndim != 1 or q.shape != (len(t), 7) or qd.shape != q.shape or len(t) < 2:
        raise InputError(f"plan: expected t (K,), q and qd (K, 7), got {t.shape}, {q.shape}, {qd.shape}")
    report = getattr(plan, "report", None)
    task = str(getattr(report, "task", None) or "plan")
    if segments:
        segs = tuple(Segment(k, str(s.get("task") or "segment"), int(s["start_index"]), int(s["end_index"]), s.get("model"))
                     for k, s in enumerate(segments))
        task = "exam"
    else:
        segs = (Segment(0, task, 0, len(t) - 1),)
    config = getattr(report, "config", None)
    return PlanTimeline(t - t[0], q, qd, segs, task, config=config if isinstance(config, dict) else None)


def scene_for_depth(depth):
    """The safety stage's scene (table and phantom, base frame) from a depth image or .npy path.

    Read as ``plan`` and ``verify-plan`` read it: the D435i intrinsics and the wrist camera at
    the home pose (:func:`deepmp_edge.core.camera.camera_extrinsics`).
    """
    if isinstance(depth, (str, Path)):
        depth = read_depth(depth, D435I)
    else:
        depth = check_depth(depth, D435I)
    return safety.scene_from_depth(depth, D435I, camera_extrinsics())


def _run_cases(timeline: PlanTimeline, scene, cases: list[tuple[float, float]], modulus: float,
               cfg: RehearsalConfig, threads: int, plan=None) -> tuple[list[RehearsalReport], object]:
    """Reports of the (stiffness factor, skin offset) cases, and the plan's schedule (``plan``
    if given: the robot's controls are the same in every case)."""
    reports = []
    chunk = max(1, threads)
    for i in range(0, len(cases), chunk):
        part = cases[i : i + chunk]
        sims = [build_model(scene, patch_stiffness(modulus * f), off, cfg) for f, off in part]
        if plan is None:
            plan = schedule(sims[0], timeline.t, timeline.q, timeline.qd, cfg, scene)
        traces = simulate_many(sims, timeline.t, timeline.q, timeline.qd, cfg, threads=threads, scene=scene, plan=plan)
        for (f, off), sim, tr in zip(part, sims, traces):
            info = {"table_height": float(scene.table_height), "has_phantom": bool(scene.has_phantom),
                    "contact_mode_s": float(tr.contact_mode.sum() * cfg.timestep),
                    "modulus_pa": modulus * f, "stiffness_factor": f, "patch_stiffness_n_per_m": sim.stiffness,
                    "skin_offset_m": off}
            reports.append(evaluate(tr, timeline, cfg, info))
    return reports, plan


def rehearse_plan(
    plan,
    depth=None,
    *,
    scene=None,
    segments: list | None = None,
    stiffness: str | float | None = None,
    skin_offset: float = 0.0,
    config: RehearsalConfig | None = None,
    sweep: bool = False,
    threads: int = 2,
    raise_on_fail: bool = True,
) -> RehearsalReport:
    """Rehearse a plan in MuJoCo and check it against the acceptance rules.

    Parameters
    ----------
    plan : plan file path, ``safety.read_plan`` dict, :class:`PlanTimeline`, or an object with
        ``t`` (K,), ``q``, ``qd`` (K, 7) such as a ``safety.SafePlan`` (see :func:`as_timeline`)
    depth : array (H, W) or path to the .npy depth image the plan was made from (ignored when
        ``scene`` is given)
    scene : ``safety.Scene``, optional, e.g. the planner's own
    segments : list of dict, optional, segment ranges for an object plan (see :func:`as_timeline`)
    stiffness : silicone name (:data:`SILICONES`) or Young's modulus in kPa (default: the config's)
    skin_offset : float, m, the skin this much higher (> 0) than the depth image says
    config : RehearsalConfig, optional; default :meth:`RehearsalConfig.from_safety` of the safety
        config the plan records (the controller the plan says the robot runs, its force limit)
    sweep : also rehearse every combination of :data:`SWEEP_STIFFNESS` x :data:`SWEEP_OFFSETS`
        (around the given stiffness and offset; the nominal case is reused); every case must pass
    threads : sweep cases simulated in parallel
    raise_on_fail : raise the first failed rule's :class:`RehearsalRefusal` (else return the report)

    Returns
    -------
    RehearsalReport of the nominal case (``sweep`` holds the sweep's cases, worst force, verdict)

    Raises
    ------
    InputError : bad plan, depth or stiffness; mujoco not installed
    RehearsalRefusal (PatchForceRefusal, ContactRefusal, TrackingRefusal, TorqueRefusal)
    """
    require_mujoco()
    timeline = as_timeline(plan, segments)
    cfg = config or RehearsalConfig.from_safety(timeline.config)
    if scene is None:
        if depth is None:
            raise InputError("rehearsal: give the depth image the plan was made from, or a scene")
        scene = scene_for_depth(depth)
    modulus = silicone_modulus(stiffness if stiffness is not None else cfg.stiffness)
    off = float(skin_offset)
    if not np.isfinite(off) or abs(off) > 0.02:
        raise InputError(f"skin_offset: expected at most 20 mm either way, got {1000 * off:g} mm")
    t0 = time.perf_counter()
    (report,), plan = _run_cases(timeline, scene, [(1.0, off)], modulus, cfg, threads)
    report.scene["stiffness"] = stiffness if stiffness is not None else cfg.stiffness
    report.scene["wall_s"] = time.perf_counter() - t0
    if sweep:
        t1 = time.perf_counter()
        cases = [(f, off + o) for f in SWEEP_STIFFNESS for o in SWEEP_OFFSETS]
        todo = [c for c in cases if c != (1.0, off)]  # the nominal case is already rehearsed
        done = dict(zip(todo, _run_cases(timeline, scene, todo, modulus, cfg, threads, plan)[0]))
        reps = [done.get(c, report) for c in cases]
        for r in done.values():
            r.trace = None
        rows = [{"stiffness_factor": f, "skin_offset_m": o, "passed": r.passed,
                 "peak_patch_force": max(s["peak_patch_force"] for s in r.segments),
                 "min_wedge_contact_share": min((s["contact_share"] for s in r.segments if s["task"] == "wpp"),
                                                default=float("nan")),
                 "saturated_time": sum(s["saturated_time"] for s in r.segments),
                 "failed": [c["rule"] for c in r.failed()], "detail": "; ".join(c["detail"] for c in r.failed())}
                for (f, o), r in zip(cases, reps)]
        worst = max(rows, key=lambda r: r["peak_patch_force"])
        report.sweep = {"cases": rows, "worst_patch_force": worst["peak_patch_force"],
                        "worst_case": {"stiffness_factor": worst["stiffness_factor"], "skin_offset_m": worst["skin_offset_m"]},
                        "all_passed": all(r["passed"] for r in rows), "wall_s": time.perf_counter() - t1}
        for (f, o), r in zip(cases, reps):
            if not r.passed:
                c = r.failed()[0]
                report.checks.append(dict(c, rule=c["rule"], passed=False,
                                          detail=f"sweep case stiffness x{f:g}, skin offset {1000 * o:+.0f} mm: {c['detail']}"))
                report.passed = False
                break
    if raise_on_fail:
        report.raise_if_failed()
    return report
