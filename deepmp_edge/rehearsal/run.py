"""Judge a rehearsal: per-segment numbers, the acceptance rules, the report and its refusals.

:func:`evaluate` turns a :class:`~deepmp_edge.rehearsal.control.Trace` (what
:func:`~deepmp_edge.rehearsal.control.simulate` recorded) into per-segment numbers and the
acceptance checks of :class:`~deepmp_edge.rehearsal.config.RehearsalConfig`. ``simulate``,
``simulate_many`` and ``Trace`` are re-exported from :mod:`deepmp_edge.rehearsal.control`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core.errors import Refusal
from deepmp_edge.rehearsal.config import TORQUE_LIMITS, RehearsalConfig
from deepmp_edge.rehearsal.control import Trace, simulate, simulate_many

__all__ = ["Trace", "simulate", "simulate_many", "evaluate", "RehearsalReport", "RehearsalRefusal",
           "PatchForceRefusal", "ContactRefusal", "TrackingRefusal", "TorqueRefusal", "RULES"]

#: Acceptance rules in the order they are checked.
RULES = ("patch_force", "other_contact", "tracking", "torque")
#: Wedge-path force profile: bins along the path's arc length.
PROFILE_BINS = 25
#: Sample spacing of the force-over-time trace kept in the report, s.
TRACE_DT = 0.01


class RehearsalRefusal(Refusal):
    """The rehearsal broke an acceptance rule (exit 3); ``rule`` names it, ``report`` has the numbers."""

    rule = "rehearsal"

    def __init__(self, message: str, report: "RehearsalReport | None" = None):
        super().__init__(f"rehearsal rule '{self.rule}' violated: {message}")
        self.report = report


class PatchForceRefusal(RehearsalRefusal):
    rule = "patch_force"


class ContactRefusal(RehearsalRefusal):
    rule = "other_contact"


class TrackingRefusal(RehearsalRefusal):
    rule = "tracking"


class TorqueRefusal(RehearsalRefusal):
    rule = "torque"


REFUSALS = {"patch_force": PatchForceRefusal, "other_contact": ContactRefusal, "tracking": TrackingRefusal,
            "torque": TorqueRefusal}


@dataclass
class RehearsalReport:
    """Per-segment numbers, the acceptance checks and the configuration that produced them."""

    config: dict
    scene: dict
    segments: list
    checks: list = field(default_factory=list)
    passed: bool = True
    sweep: dict | None = None
    trace: dict | None = None

    def failed(self) -> list[dict]:
        return [c for c in self.checks if not c["passed"]]

    def to_dict(self) -> dict:
        return {"passed": self.passed, "checks": self.checks, "segments": self.segments, "config": self.config,
                "scene": self.scene, "sweep": self.sweep, "trace": self.trace}

    def raise_if_failed(self) -> None:
        bad = self.failed()
        if bad:
            c = bad[0]
            more = f" (and {len(bad) - 1} more failed check(s))" if len(bad) > 1 else ""
            raise REFUSALS[c["rule"]](c["detail"] + more, self)


def _profile(trace: Trace, idx: np.ndarray) -> list:
    """Force along the planned contact path: [arc length mm, peak N in the bin] per bin."""
    p = trace.contact_des[idx]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if s[-1] <= 0:
        return []
    b = np.minimum((s / s[-1] * PROFILE_BINS).astype(int), PROFILE_BINS - 1)
    f = trace.patch_force[idx]
    peak = np.zeros(PROFILE_BINS)
    np.maximum.at(peak, b, f)
    centres = (np.arange(PROFILE_BINS) + 0.5) * s[-1] / PROFILE_BINS
    return [[round(1000 * c, 2), round(float(v), 3)] for c, v in zip(centres, peak)]


def evaluate(trace: Trace, timeline, config: RehearsalConfig | None = None, scene_info: dict | None = None) -> RehearsalReport:
    """Per-segment numbers and the acceptance checks of ``config`` for a trace of ``timeline``."""
    cfg = config or RehearsalConfig()
    dt = cfg.timestep
    n = len(trace.t)
    # sample -> segment by time; the final hold belongs to the last segment
    t_plan = timeline.t
    seg_of = np.zeros(n, dtype=int)
    for k, seg in enumerate(timeline.segments):
        seg_of[trace.t >= t_plan[seg.start] - 1e-9] = k
    thr = cfg.contact_threshold
    in_contact = trace.patch_force > thr
    # tracking: in contact mode the controller gives way along the finger axis by design (the
    # joint motion w, the soft direction): that part of the error is the yield, not a tracking
    # error, as long as the finger is not deeper than planned; across the axis the contact point
    # is judged as in free motion
    e_q = trace.q - trace.q_des
    w = trace.soft_direction
    err_q = np.abs(e_q - w * np.einsum("ti,ti->t", e_q, w)[:, None])
    e_p = trace.contact - trace.contact_des
    axial = np.einsum("ti,ti->t", e_p, trace.axis_des)  # > 0: deeper than planned
    tangential = np.linalg.norm(e_p - axial[:, None] * trace.axis_des, axis=1)
    cm = trace.contact_mode
    err_p = np.where(cm, np.maximum(tangential, np.clip(axial, 0.0, None)), np.linalg.norm(e_p, axis=1))
    yield_ = np.where(cm, np.clip(-axial, 0.0, None), 0.0)
    raw_q, raw_p = np.abs(e_q), np.linalg.norm(e_p, axis=1)
    tau_frac = np.abs(trace.tau) / TORQUE_LIMITS
    segments, checks = [], []
    worst_force = (0.0, None, 0.0)
    others: list[dict] = []
    worst_tracking = [0.0, 0.0, None, 0.0]  # joint err, patch err, segment, time
    worst_tau = (0.0, None, 0, 0.0)
    for k, seg in enumerate(timeline.segments):
        idx = np.flatnonzero(seg_of == k)
        if len(idx) == 0:
            continue
        f = trace.patch_force[idx]
        c = in_contact[idx]
        seg_others = []
        for which, arr in (("table", trace.table_force), ("phantom", trace.phantom_force)):
            for j, body in enumerate(trace.bodies):
                a = arr[idx, j]
                hit = np.flatnonzero(a > thr)
                if len(hit):
                    seg_others.append({"body": body, "with": which, "peak_force": float(a.max()),
                                       "first_t": float(trace.t[idx[hit[0]]]), "duration": float(len(hit) * dt)})
        eq = err_q[idx].max()
        ep = err_p[idx].max()
        tf = tau_frac[idx]
        jt = int(np.argmax(tf.max(axis=0)))
        rec = {
            "index": seg.index,
            "task": seg.task,
            "model": seg.model,
            "t_start": float(t_plan[seg.start]),
            "t_end": float(trace.t[idx[-1]]),
            "peak_patch_force": float(f.max()),
            "peak_patch_force_t": float(trace.t[idx[int(np.argmax(f))]]),
            "mean_patch_force": float(f[c].mean()) if c.any() else 0.0,
            "contact_time": float(c.sum() * dt),
            "peak_indentation": float(trace.indentation[idx].max()),
            "final_patch_force": float(f[-1]),
            "other_contacts": seg_others,
            "contact_share": float(c.mean()),
            "contact_mode_time": float(cm[idx].sum() * dt),
            "peak_normal_command": float(trace.normal_command[idx].max()),
            "saturated_time": float((trace.normal_command[idx] >= 0.999 * cfg.contact_force_saturation).sum() * dt),
            "tracking_joint": float(eq),
            "tracking_patch": float(ep),
            "peak_yield": float(yield_[idx].max()),
            "tracking_joint_raw": float(raw_q[idx].max()),
            "tracking_patch_raw": float(raw_p[idx].max()),
            "peak_torque": np.abs(trace.tau[idx]).max(axis=0).tolist(),
            "peak_torque_fraction": float(tf.max()),
            "peak_torque_joint": jt + 1,
        }
        if seg.task == "wpp":
            rec["force_profile"] = _profile(trace, idx)
        segments.append(rec)
        if rec["peak_patch_force"] >= worst_force[0]:
            worst_force = (rec["peak_patch_force"], seg, rec["peak_patch_force_t"])
        others += [dict(o, segment=seg.index, task=seg.task) for o in seg_others]
        if eq / cfg.tracking_joint + ep / cfg.tracking_patch > worst_tracking[0] / cfg.tracking_joint + worst_tracking[1] / cfg.tracking_patch:
            worst_tracking = [eq, ep, seg, 0.0]
        if rec["peak_torque_fraction"] >= worst_tau[0]:
            worst_tau = (rec["peak_torque_fraction"], seg, jt + 1, rec["peak_torque"][jt])

    def where(seg):
        return f"segment {seg.index} ({seg.task})" if seg is not None else "no segment"

    fmax, fseg, ft = worst_force
    checks.append({"rule": "patch_force", "value": fmax, "limit": cfg.force_limit, "passed": fmax <= cfg.force_limit,
                   "detail": f"peak patch force {fmax:.2f} N (limit {cfg.force_limit:g} N) in {where(fseg)} at t = {ft:.3f} s"})
    if others:
        o = min(others, key=lambda x: x["first_t"])
        det = (f"{o['body']} touches the {o['with']} ({o['peak_force']:.2f} N) in segment {o['segment']} ({o['task']}) "
               f"at t = {o['first_t']:.3f} s; {len(others)} contact(s) off the tactile finger")
    else:
        det = "only the tactile finger touches, and only the phantom"
    checks.append({"rule": "other_contact", "value": float(len(others)), "limit": 0.0, "passed": not others, "detail": det})
    eq, ep, tseg, _ = worst_tracking
    ok = eq <= cfg.tracking_joint and ep <= cfg.tracking_patch
    checks.append({"rule": "tracking", "value": max(eq / cfg.tracking_joint, ep / cfg.tracking_patch), "limit": 1.0,
                   "passed": bool(ok),
                   "detail": f"tracking error {eq:.4f} rad (limit {cfg.tracking_joint:g}; in contact mode without "
                             f"the designed yield), contact point {1000 * ep:.2f} mm (limit "
                             f"{1000 * cfg.tracking_patch:g} mm; in contact mode without the designed yield along the "
                             f"finger axis), worst in {where(tseg)}"})
    tf, tseg, tj, tv = worst_tau
    checks.append({"rule": "torque", "value": tf, "limit": cfg.torque_fraction, "passed": tf <= cfg.torque_fraction,
                   "detail": f"peak torque {tv:.2f} Nm on joint {tj} = {100 * tf:.0f} % of its limit "
                             f"(at most {100 * cfg.torque_fraction:.0f} %) in {where(tseg)}"})
    step = max(1, int(round(TRACE_DT / dt)))
    trace_rec = {"dt": step * dt, "patch_force": np.round(trace.patch_force[::step], 3).tolist(),
                 "indentation": np.round(trace.indentation[::step], 6).tolist(),
                 "segment": seg_of[::step].tolist()}
    return RehearsalReport(config=cfg.to_dict(), scene=dict(scene_info or {}), segments=segments, checks=checks,
                           passed=all(c["passed"] for c in checks), trace=trace_rec)
