"""Execute a plan in MuJoCo under joint impedance control and judge what the phantom feels.

:func:`simulate` tracks the plan's 1 kHz trajectory (held at its first sample for
``settle`` s before, not measured, and at its last for ``settle`` s after) with the impedance
actuators of :mod:`deepmp_edge.rehearsal.model`: the control of every step is known in advance,
``tau = kp (q_d - q) + kd (qd_d - qd) + g(q)`` clipped to the torque limits, so the whole
rollout runs inside MuJoCo (``mujoco.rollout``) without a Python step loop. :func:`evaluate`
turns the trace into per-segment numbers and the acceptance checks of
:class:`~deepmp_edge.rehearsal.config.RehearsalConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core.errors import Refusal
from deepmp_edge.rehearsal.config import TORQUE_LIMITS, RehearsalConfig
from deepmp_edge.rehearsal.model import ROBOT_BODIES, SimModel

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


@dataclass(frozen=True)
class Trace:
    """What happened, one row per 1 ms step of the measured part (plan plus final hold).

    Attributes
    ----------
    t : (N,) s;  q, q_des : (N, 7) rad;  tau : (N, 7) Nm (controller + gravity compensation)
    contact, contact_des : (N, 3) m, actual and planned contact point (base frame)
    patch_force : (N,) N, force of the skin on the tactile finger: the silicone spring and damper
        under the patch, plus the net contact force on the left finger's own geometry if it
        reaches the skin
    indentation : (N,) m, compression of the skin under the patch
    table_force : (N, B) N, net force of the table on each body of ``bodies``
    phantom_force : (N, B) N, net force of the phantom on each body (left finger: in patch_force)
    bodies : tuple of B robot body names (plus 'tactile_patch' last, for the table only)
    """

    t: np.ndarray
    q: np.ndarray
    q_des: np.ndarray
    tau: np.ndarray
    contact: np.ndarray
    contact_des: np.ndarray
    patch_force: np.ndarray
    indentation: np.ndarray
    table_force: np.ndarray
    phantom_force: np.ndarray
    bodies: tuple


def _resample(t: np.ndarray, x: np.ndarray, ts: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(ts, t, x[:, j]) for j in range(x.shape[1])])


def _controls(sim: SimModel, t: np.ndarray, q: np.ndarray, qd: np.ndarray, cfg: RehearsalConfig):
    """Uniform 1 kHz desired states and the rollout's controls (pre-hold, plan, post-hold)."""
    dt = cfg.timestep
    n = int(np.floor(t[-1] / dt + 1e-9)) + 1
    ts = dt * np.arange(n)
    q_des, qd_des = _resample(t, q, ts), _resample(t, qd, ts)
    n_hold = int(round(cfg.settle / dt))
    q_all = np.vstack([np.repeat(q_des[:1], n_hold, 0), q_des, np.repeat(q_des[-1:], n_hold, 0)])
    qd_all = np.vstack([np.zeros((n_hold, 7)), qd_des, np.zeros((n_hold, 7))])
    ratio = np.asarray(cfg.kd) / np.asarray(cfg.kp)
    # affine actuator: kp * ctrl - kp q - kd qd = kp (q_d - q) + kd (qd_d - qd) with ctrl = q_d + kd/kp qd_d
    return q_all + ratio * qd_all, q_all, n_hold


def _initial_state(sim: SimModel, q0: np.ndarray):
    import mujoco

    m = sim.model
    d = mujoco.MjData(m)
    d.qpos[sim.arm_qpos] = q0
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    return state


def simulate_many(sims: list[SimModel], t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                  config: RehearsalConfig | None = None, threads: int = 1) -> list[Trace]:
    """Rehearse one plan in several scenes (same size signature, e.g. a sweep) in parallel."""
    import mujoco
    from mujoco import rollout

    cfg = config or RehearsalConfig()
    ctrl, q_all, n_hold = _controls(sims[0], t, q, qd, cfg)
    models = [s.model for s in sims]
    datas = [mujoco.MjData(models[0]) for _ in range(max(1, min(threads, len(sims))))]
    init = np.stack([_initial_state(s, q[0]) for s in sims])
    _, sens = rollout.rollout(models, datas, init, np.broadcast_to(ctrl, (len(sims),) + ctrl.shape))
    return [_trace(s, sens[k, n_hold:], q_all[n_hold:], cfg) for k, s in enumerate(sims)]


def simulate(sim: SimModel, t: np.ndarray, q: np.ndarray, qd: np.ndarray, config: RehearsalConfig | None = None) -> Trace:
    """Rehearse one plan: t (K,), q and qd (K, 7) -> :class:`Trace`."""
    return simulate_many([sim], t, q, qd, config)[0]


def _norm(sd: np.ndarray, sl: slice) -> np.ndarray:
    return np.linalg.norm(sd[:, sl][:, 1:4], axis=1)  # [found, fx, fy, fz]


def _contact_points(sim: SimModel, q: np.ndarray) -> np.ndarray:
    """Contact point (the ``tactile_contact`` site) at each configuration, (T, 3), by MuJoCo's kinematics."""
    import mujoco

    m = sim.model
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tactile_contact")
    out = np.empty((len(q), 3))
    for i, qi in enumerate(q):
        d.qpos[sim.arm_qpos] = qi
        mujoco.mj_kinematics(m, d)
        out[i] = d.site_xpos[site]
    return out


def _trace(sim: SimModel, sd: np.ndarray, q_des: np.ndarray, cfg: RehearsalConfig) -> Trace:
    s = sim.sensors
    n = len(sd)
    q = np.column_stack([sd[:, s[f"q_panda_joint{i}"]][:, 0] for i in range(1, 8)])
    tau = np.column_stack([sd[:, s[f"tau_panda_joint{i}"]][:, 0] for i in range(1, 8)])
    zero = np.zeros(n)
    # what the skin exerts on the patch: its spring and damper (the contact behind them is stiff)
    ind = sd[:, s["q_skin"]][:, 0]
    touching = sd[:, s["patch_table"]][:, 0] > 0
    if "patch_phantom" in s:
        touching |= sd[:, s["patch_phantom"]][:, 0] > 0
    patch = np.where(touching, np.clip(sim.stiffness * ind + sim.damping * sd[:, s["qd_skin"]][:, 0], 0.0, None), 0.0)
    finger = _norm(sd, s["phantom_panda_leftfinger"]) if "phantom_panda_leftfinger" in s else zero
    bodies = ROBOT_BODIES + ("tactile_patch",)
    table = np.column_stack([_norm(sd, s[f"table_{b}"]) for b in ROBOT_BODIES] + [_norm(sd, s["patch_table"])])
    phantom = np.column_stack(
        [(_norm(sd, s[f"phantom_{b}"]) if f"phantom_{b}" in s and b != "panda_leftfinger" else zero)
         for b in ROBOT_BODIES] + [zero]
    )
    contact_des = _contact_points(sim, q_des)
    return Trace(
        t=cfg.timestep * np.arange(n),
        q=q,
        q_des=q_des,
        tau=tau,
        contact=sd[:, s["contact_pos"]],
        contact_des=contact_des,
        patch_force=patch + finger,
        indentation=ind,
        table_force=table,
        phantom_force=phantom,
        bodies=bodies,
    )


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
    err_q = np.abs(trace.q - trace.q_des)
    err_p = np.linalg.norm(trace.contact - trace.contact_des, axis=1)
    free = ~in_contact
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
        fr = free[idx]
        seg_others = []
        for which, arr in (("table", trace.table_force), ("phantom", trace.phantom_force)):
            for j, body in enumerate(trace.bodies):
                a = arr[idx, j]
                hit = np.flatnonzero(a > thr)
                if len(hit):
                    seg_others.append({"body": body, "with": which, "peak_force": float(a.max()),
                                       "first_t": float(trace.t[idx[hit[0]]]), "duration": float(len(hit) * dt)})
        eq = err_q[idx][fr].max() if fr.any() else 0.0
        ep = err_p[idx][fr].max() if fr.any() else 0.0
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
            "tracking_joint_free": float(eq),
            "tracking_patch_free": float(ep),
            "tracking_joint_all": float(err_q[idx].max()),
            "tracking_patch_all": float(err_p[idx].max()),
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
                   "detail": f"tracking error outside contact {eq:.4f} rad (limit {cfg.tracking_joint:g}), contact point "
                             f"{1000 * ep:.2f} mm (limit {1000 * cfg.tracking_patch:g} mm), worst in {where(tseg)}"})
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
