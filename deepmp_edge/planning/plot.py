"""Pictures of plans for people: where the finger goes on the image, and how it moves over time.

:func:`plot_plan` draws one PNG: on the left the input frame with the nipple and target markers
and the contact path projected into it (clipped to the image); on the right, over time, the
joint positions, velocities, accelerations and jerks normalised by Franka's limits (1 = the
limit), the contact point's speed against the safety stage's caps, and the contact point's
clearance above the skin and indentation into it, with the slow zone (contact point within the
approach distance of the skin, where the cap is the approach speed) shaded in every panel.

:func:`plan_series` computes those series (pure numpy, tested on its own). Matplotlib is
imported inside :func:`plot_plan` (a Figure on its own Agg canvas: no pyplot, no display), so
the planner's import time does not pay for it.

Speed (a 57 s exam, 14 segments): the contact point of every 1 kHz sample by one batched
forward-kinematics pass (:func:`_contact_points`); the segment starts and the slow zone drawn as
one collection per panel; titles placed at the top of their axes (``y=1.0``, where
matplotlib's search for decorations above them put them anyway); hidden tick labels switched off
instead of made invisible; PNG written at zlib level 1. The pixels are the same as before.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from deepmp_edge.core.camera import D435I, Intrinsics, camera_extrinsics, project, transform_points
from deepmp_edge.core.robot import load_panda
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.robot_geometry import contact_points
from deepmp_edge.safety.scene import scene_from_depth

__all__ = ["PlanSeries", "plan_series", "plot_plan", "project_path", "SEGMENT_COLOURS"]

SEGMENT_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")
JOINT_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")
SLOW_COLOUR = "#fdd9a0"


@dataclass(frozen=True)
class PlanSeries:
    """Time series of a sequence of plan segments, concatenated in execution order.

    Attributes
    ----------
    t : (K,) s, from the first segment's start
    q_norm : (K, 7) position as 2 (q - mid) / range: -1 and +1 are the joint limits
    qd_norm, qdd_norm : (K, 7) velocity and acceleration over Franka's limits
    jerk_norm : (K, 7) finite-difference jerk (1 kHz) over Franka's limits
    contact : (K, 3) m, contact point in the base frame
    speed : (K,) m/s, contact-point speed
    cap : (K,) m/s, the safety stage's speed cap (approach speed in the slow zone, free speed out)
    clearance : (K,) m, height of the contact point above the skin or table (NaN without a scene)
    indentation : (K,) m, depth of the contact point below the skin (0 above it; NaN without a scene)
    slow : (K,) bool, the slow zone: clearance below the approach distance
    segment : (K,) int, index of the segment each sample belongs to
    """

    t: np.ndarray
    q_norm: np.ndarray
    qd_norm: np.ndarray
    qdd_norm: np.ndarray
    jerk_norm: np.ndarray
    contact: np.ndarray
    speed: np.ndarray
    cap: np.ndarray
    clearance: np.ndarray
    indentation: np.ndarray
    slow: np.ndarray
    segment: np.ndarray


def _safety_config() -> SafetyConfig:
    return SafetyConfig.load()


def plan_series(plans: Sequence[object], scene: object | None = None, config: object | None = None) -> PlanSeries:
    """The series of :class:`PlanSeries` for planner.Plan segments (each with ``safe.t``, ``safe.q``, ...).

    Parameters
    ----------
    scene : safety.Scene, optional: the measured table and skin (clearance and indentation)
    config : safety.SafetyConfig, optional (default: the installed one)
    """
    cfg = config if config is not None else _safety_config()
    lim = load_panda().limits
    mid, half = (lim.upper + lim.lower) / 2, (lim.upper - lim.lower) / 2
    ts, qs, qds, qdds, jerks, segs = [], [], [], [], [], []
    offset = 0.0
    for k, plan in enumerate(plans):
        safe = plan.safe
        t = np.asarray(safe.t, dtype=float)
        q = np.asarray(safe.q, dtype=float)
        qdd = np.asarray(safe.qdd, dtype=float)
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
        jerk = np.gradient(qdd, dt, axis=0) if len(t) > 1 else np.zeros_like(qdd)
        ts.append(t - t[0] + offset)
        qs.append(q)
        qds.append(np.asarray(safe.qd, dtype=float))
        qdds.append(qdd)
        jerks.append(jerk)
        segs.append(np.full(len(t), k))
        offset = ts[-1][-1]
    t = np.concatenate(ts)
    q = np.concatenate(qs)
    contact = _contact_points(q)
    dt_all = np.gradient(t) if len(t) > 1 else np.ones(1)
    speed = np.linalg.norm(np.gradient(contact, axis=0), axis=1) / np.maximum(dt_all, 1e-9)
    if scene is not None:
        below = np.asarray(scene.depth(contact), dtype=float)  # surface height - z: > 0 inside the skin
        below = np.where(np.isfinite(below), below, -np.inf)
        above_table = contact[:, 2] - float(scene.table_height)
        skin = _distance_to(contact, np.asarray(scene.phantom_vertices, dtype=float), t)
        clearance = np.where(below > 0, 0.0, np.maximum(np.minimum(skin, above_table), 0.0))
        indentation = np.maximum(below, 0.0)
        slow = clearance < float(cfg.approach_distance)
    else:
        clearance = np.full(len(t), np.nan)
        indentation = np.full(len(t), np.nan)
        slow = np.zeros(len(t), dtype=bool)
    cap = np.where(slow, float(cfg.approach_speed), float(cfg.free_speed))
    return PlanSeries(
        t=t,
        q_norm=(q - mid) / half,
        qd_norm=np.concatenate(qds) / lim.velocity,
        qdd_norm=np.concatenate(qdds) / lim.acceleration,
        jerk_norm=np.concatenate(jerks) / lim.jerk,
        contact=contact,
        speed=speed,
        cap=cap,
        clearance=clearance,
        indentation=indentation,
        slow=slow,
        segment=np.concatenate(segs),
    )


def _contact_points(q: np.ndarray) -> np.ndarray:
    """The contact point (K, 3) m in the base frame for q (K, 7): ``forward_kinematics(q)[0]``
    batched in numpy (:func:`deepmp_edge.safety.robot_geometry.contact_points`, equal to ~1e-16 m)
    instead of one pinocchio call per sample (0.4-0.6 s on a 57 s exam; this ~0.1 s)."""
    return contact_points(np.asarray(q, dtype=float).reshape(-1, 7))


def _distance_to(points: np.ndarray, vertices: np.ndarray, t: np.ndarray, samples: int = 1500, chunk: int = 200) -> np.ndarray:
    """Distance (K,) m from each of ``points`` (K, 3) to the nearest of ``vertices`` (V, 3), computed
    on at most ``samples`` points and interpolated over ``t`` (inf without vertices)."""
    if len(vertices) == 0 or len(points) == 0:
        return np.full(len(points), np.inf)
    idx = np.unique(np.r_[np.arange(0, len(points), max(1, len(points) // samples)), len(points) - 1])
    sub = points[idx]
    d = np.concatenate([np.sqrt(((sub[a : a + chunk, None, :] - vertices[None]) ** 2).sum(-1)).min(axis=1) for a in range(0, len(sub), chunk)])
    return np.interp(t, t[idx], d)


def project_path(points: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of base-frame points (N, 3); NaN where a point is behind the camera or
    outside the image (so a drawn path is clipped to the image)."""
    cam = transform_points(np.linalg.inv(extrinsics), np.asarray(points, dtype=float))
    uv = np.asarray(project(cam, intr), dtype=float)
    inside = (cam[:, 2] > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
    uv[~inside] = np.nan
    return uv


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b] of the True runs of a boolean array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def _markers(plans: Sequence[object]) -> tuple[list[np.ndarray], list[tuple[int, np.ndarray]]]:
    """(nipple positions, [(segment, target position)]) in the base frame, from the task goals."""
    nipples, targets = [], []
    for k, plan in enumerate(plans):
        goal = getattr(plan, "goal", None)
        if goal is None:
            continue
        if goal.task == "rtp":
            nipples.append(np.asarray(goal.goal, dtype=float))
        else:
            if goal.start is not None:
                nipples.append(np.asarray(goal.start, dtype=float))
            targets.append((k, np.asarray(goal.goal, dtype=float)))
    return nipples, targets


def plot_plan(
    path: str | Path,
    image: np.ndarray,
    plans: Sequence[object],
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    scene: object | None = None,
) -> Path:
    """Draw plans into a PNG (see the module docstring for the panels).

    Parameters
    ----------
    image : array, shape (H, W, 3), uint8 RGB, the input frame at the home pose
    plans : sequence of planner.Plan (one per segment, executed in order)
    depth : array, shape (H, W), metres, optional: the frame's depth, from which the skin is
        measured for the clearance and indentation panel (or pass ``scene``)
    scene : safety.Scene, optional: the measured scene itself
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # a figure of its own: no pyplot state
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    ext = camera_extrinsics() if extrinsics is None else np.asarray(extrinsics, dtype=float)
    cfg = _safety_config()
    if scene is None and depth is not None:
        scene = scene_from_depth(np.asarray(depth, dtype=np.float32), intr, ext)
    ser = plan_series(plans, scene, cfg)
    h, w = image.shape[:2]

    fig = Figure(figsize=(16, 9.5), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(6, 2, width_ratios=[1.25, 1.0], wspace=0.16, hspace=0.42, left=0.02, right=0.985, top=0.93, bottom=0.06)
    ax_img = fig.add_subplot(grid[:, 0])
    ax_img.imshow(image)
    handles = []
    palpated = []  # image points of the wedges: the view zooms onto them
    for k, plan in enumerate(plans):
        colour = SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)]
        sel = ser.segment == k
        pts = ser.contact[sel][:: max(1, int(sel.sum()) // 400)]
        uv = project_path(pts, intr, ext)
        if plan.task == "wpp":
            palpated.append(uv[np.isfinite(uv[:, 0])])
        ax_img.plot(uv[:, 0], uv[:, 1], "-", color="white", lw=4, alpha=0.7)
        ax_img.plot(uv[:, 0], uv[:, 1], "-", color=colour, lw=2)
        ok = np.flatnonzero(np.isfinite(uv[:, 0]))
        if len(ok):
            if ok[0] == 0:  # the start is in the image
                ax_img.plot(*uv[0], "o", color=colour, ms=7, mec="white", mew=1.5, zorder=6)
            if ok[-1] == len(uv) - 1:
                ax_img.plot(*uv[-1], "s", color=colour, ms=6, mec="white", mew=1.2, zorder=6)
        off = int(np.sum(~np.isfinite(uv[:, 0])))
        label = f"{plan.task.upper()} {plan.model_id or 'transfer'} ({plan.duration:.1f} s)"
        if off:
            label += f", {100 * off / len(uv):.0f} % outside the image"
        handles.append(Line2D([], [], color=colour, lw=2, label=label))
    nipples, targets = _markers(plans)
    if nipples:
        uv = project_path(np.array(nipples[:1]), intr, ext)
        ax_img.plot(uv[:, 0], uv[:, 1], "+", color="yellow", ms=26, mew=2.5, zorder=4)
        ax_img.plot(uv[:, 0], uv[:, 1], "o", mfc="none", mec="yellow", ms=18, mew=2, zorder=4)
        handles.append(Line2D([], [], marker="o", color="yellow", mfc="none", ls="", ms=10, mew=2, label="nipple (from the task goal)"))
    for k, pos in targets:
        uv = project_path(pos[None], intr, ext)
        ax_img.plot(uv[:, 0], uv[:, 1], "X", color=SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)], ms=14, mec="black", mew=1.2, zorder=5)
    if targets:
        handles.append(Line2D([], [], marker="X", color="grey", mec="black", ls="", ms=10, label="WPP target (wedge end)"))
    handles += [
        Line2D([], [], marker="o", color="grey", mec="white", ls="", ms=7, label="path start"),
        Line2D([], [], marker="s", color="grey", mec="white", ls="", ms=7, label="path end (contact)"),
    ]
    seen = np.concatenate(palpated) if palpated else np.zeros((0, 2))
    if len(seen):  # zoom onto the palpated skin (the reach comes in from the image's edge)
        lo, hi = seen.min(axis=0), seen.max(axis=0)
        half = max(90.0, 0.8 * float(np.max(hi - lo)))
        c = 0.5 * (lo + hi)
        x0, x1 = max(-0.5, c[0] - half * w / h), min(w - 0.5, c[0] + half * w / h)
        y0, y1 = max(-0.5, c[1] - half), min(h - 0.5, c[1] + half)
        title = "contact paths projected into the home image (zoomed onto the wedges)"
    else:
        (x0, x1), (y0, y1) = (-0.5, w - 0.5), (-0.5, h - 0.5)
        title = "contact path projected into the home image (clipped to the image)"
    ax_img.set_xlim(x0, x1)
    ax_img.set_ylim(y1, y0)
    ax_img.set_xticks([])
    ax_img.set_yticks([])
    ax_img.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.0, -0.01), ncol=2, fontsize=8,
                  framealpha=0.85)
    ax_img.set_title(title, fontsize=10, y=1.0)  # y given: no search for decorations above (none)

    axes = [fig.add_subplot(grid[i, 1]) for i in range(6)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    t = ser.t
    step = max(1, len(t) // 3000)
    ts = t[::step]
    panels = (
        (axes[0], ser.q_norm, "position", None),
        (axes[1], ser.qd_norm, "velocity", cfg.velocity_scale),
        (axes[2], ser.qdd_norm, "acceleration", cfg.acceleration_scale),
        (axes[3], ser.jerk_norm, "jerk", None),
    )
    for ax, x, name, scale in panels:
        for j in range(7):
            ax.plot(ts, x[::step, j], color=JOINT_COLOURS[j], lw=1.1, label=f"j{j + 1}")
        ax.axhline(1, color="k", ls="--", lw=0.8)
        ax.axhline(-1, color="k", ls="--", lw=0.8)
        if scale is not None:
            ax.axhline(scale, color="k", ls=":", lw=0.8)
            ax.axhline(-scale, color="k", ls=":", lw=0.8)
        peak = float(np.nanmax(np.abs(x))) if x.size else 0.0
        ax.set_ylim(-1.15, 1.15)
        what = "(q - mid) / half range" if name == "position" else f"{name} / Franka limit"
        extra = f", planner limit {scale:g} dotted" if scale is not None else ""
        ax.set_title(f"joint {what} (limits dashed{extra}); peak |{peak:.2f}|", fontsize=9, y=1.0)
    axes[0].legend(ncol=7, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 1.0), framealpha=0.7, handlelength=1.2, columnspacing=0.8)

    ax = axes[4]
    ax.plot(ts, 1000 * ser.speed[::step], color="#1f77b4", lw=1.2, label="contact-point speed")
    ax.plot(ts, 1000 * ser.cap[::step], color="#d62728", lw=1.2, ls="--", drawstyle="steps-post", label="cap")
    ax.set_ylim(0, 1000 * max(float(cfg.free_speed) * 1.15, float(np.nanmax(ser.speed)) * 1.1 if len(t) else 0))
    ax.fill_between([], [], color=SLOW_COLOUR, label=f"slow zone (contact point within {1000 * cfg.approach_distance:g} mm of the skin)")
    ax.set_title(f"contact-point speed (mm/s): cap {1000 * cfg.free_speed:.0f} free, {1000 * cfg.approach_speed:.0f} in the slow zone", fontsize=9, y=1.0)
    ax.legend(fontsize=7, loc="center left", framealpha=0.8)

    ax = axes[5]
    if np.isfinite(ser.clearance).any():
        ax.plot(ts, 1000 * ser.clearance[::step], color="#2ca02c", lw=1.2, label="distance to the skin / table")
        ax.plot(ts, 1000 * ser.indentation[::step], color="#9467bd", lw=1.2, label="indentation into skin")
        ax.axhline(1000 * cfg.indentation_limit, color="#9467bd", ls="--", lw=0.8, label=f"indentation limit {1000 * cfg.indentation_limit:g} mm")
        ax.axhline(1000 * cfg.approach_distance, color="#d62728", ls=":", lw=0.8, label=f"slow-zone distance {1000 * cfg.approach_distance:g} mm")
        top = max(60.0, 1000 * cfg.approach_distance * 1.5)
        ax.set_ylim(-1, min(top, max(1000 * float(np.nanmax(ser.clearance)) * 1.05, 1000 * cfg.approach_distance * 1.3)))
        ax.legend(fontsize=7, loc="upper right", framealpha=0.7, ncol=2)
        ax.set_title("contact point vs the measured skin (mm)", fontsize=9, y=1.0)
    else:
        ax.text(0.5, 0.5, "no depth given: clearance and indentation not drawn", ha="center", va="center", transform=ax.transAxes, fontsize=9)
        ax.set_title("contact point vs the measured skin (mm)", fontsize=9, y=1.0)
    ax.set_xlabel("time (s)", fontsize=9)

    starts = [t[ser.segment == k][0] for k in range(1, len(plans))]
    spans = [[(t[a], 0), (t[a], 1), (t[b], 1), (t[b], 0)] for a, b in _spans(ser.slow)]
    for ax in axes:
        if spans:  # the slow zone: one collection per panel, the rectangles axvspan draws
            ax.add_collection(PolyCollection(spans, transform=ax.get_xaxis_transform(), facecolors=SLOW_COLOUR, alpha=0.6,
                                             linewidths=0, zorder=0), autolim=False)
        if starts:  # the segments' starts: one collection per panel (an axvline each took 4 ms)
            ax.vlines(starts, 0, 1, transform=ax.get_xaxis_transform(), colors="grey", lw=0.8, linestyles="-.")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.25)
        ax.set_xlim(t[0], t[-1])
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    slow_s = float(np.sum(np.diff(t)[ser.slow[:-1]])) if len(t) > 1 else 0.0
    verdict = "SAFE" if all(p.safe.report.passed for p in plans) else "REFUSED"
    fig.suptitle(
        f"deepmp-edge plan: {len(plans)} segment(s), {t[-1]:.1f} s at 1 kHz ({slow_s:.1f} s in the slow zone, shaded), {verdict}",
        fontsize=12,
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, pil_kwargs={"compress_level": 1})  # the same pixels; zlib level 6 took 0.1-0.4 s more
    tmp.replace(out)
    return out
