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

import copy
from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core.errors import Refusal
from deepmp_edge.rehearsal.config import TORQUE_LIMITS, RehearsalConfig
from deepmp_edge.rehearsal.model import ROBOT_BODIES, SimModel, normal_gains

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
    axis, axis_des : (N, 3), actual and planned finger axis (the tactile frame's z)
    contact_mode : (N,) bool, the contact controller runs (else the joint impedance)
    soft_direction : (N, 7), unit joint-space direction the contact controller leaves to the
        normal spring (zeros in free mode)
    normal_command : (N,) N, the contact controller's force along the finger axis (0 outside
        contact mode; saturated at ``contact_force_saturation``)
    patch_force : (N,) N, force of the skin on the tactile finger: the magnitude of the net
        contact force (normal and friction) on the patch, plus that on the left finger's own
        geometry if it reaches the skin
    indentation : (N,) m, compression of the skin under the patch
    spring_force : (N,) N, the silicone spring's force K * indentation (the axial part of the
        patch force at rest)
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
    axis_des: np.ndarray
    axis: np.ndarray
    contact_mode: np.ndarray
    soft_direction: np.ndarray
    normal_command: np.ndarray
    patch_force: np.ndarray
    indentation: np.ndarray
    spring_force: np.ndarray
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
    return q_all + ratio * qd_all, q_all, qd_all, n_hold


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


#: Planned tactile frames are computed every this many 1 ms steps and interpolated between.
FK_STRIDE = 5


def tactile_frames(sim: SimModel, q: np.ndarray, stride: int = FK_STRIDE):
    """Planned tactile frame at each configuration by MuJoCo's kinematics.

    Computed every ``stride`` rows and interpolated linearly between (positions; rotation
    matrices re-orthonormalised): at the plan's speeds (<= 0.25 m/s, smooth) the interpolation
    error is below a micrometre.

    Returns
    -------
    pos : (T, 3) m;  rot : (T, 3, 3), columns the frame's axes (z: the finger axis)
    """
    import mujoco

    m = sim.model
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tactile_contact")
    n = len(q)
    idx = np.unique(np.r_[np.arange(0, n, max(1, stride)), n - 1])
    pos, rot = np.empty((len(idx), 3)), np.empty((len(idx), 9))
    for k, i in enumerate(idx):
        d.qpos[sim.arm_qpos] = q[i]
        mujoco.mj_kinematics(m, d)
        pos[k], rot[k] = d.site_xpos[site], d.site_xmat[site]
    if len(idx) == n:
        return pos, rot.reshape(n, 3, 3)
    rows = np.arange(n)
    p = np.column_stack([np.interp(rows, idx, pos[:, j]) for j in range(3)])
    r = np.column_stack([np.interp(rows, idx, rot[:, j]) for j in range(9)]).reshape(n, 3, 3)
    z = r[:, :, 2] / np.linalg.norm(r[:, :, 2], axis=1, keepdims=True)  # Gram-Schmidt from the finger axis
    x = r[:, :, 0] - np.einsum("ti,ti->t", r[:, :, 0], z)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return p, np.stack([x, np.cross(z, x), z], axis=2)


def _quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), (T, 4), of rotation matrices (T, 3, 3)."""
    r = rot
    w = np.sqrt(np.clip(1 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2], 0, None)) / 2
    x = np.copysign(np.sqrt(np.clip(1 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 0, None)) / 2, r[:, 2, 1] - r[:, 1, 2])
    y = np.copysign(np.sqrt(np.clip(1 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2], 0, None)) / 2, r[:, 0, 2] - r[:, 2, 0])
    z = np.copysign(np.sqrt(np.clip(1 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2], 0, None)) / 2, r[:, 1, 0] - r[:, 0, 1])
    qt = np.column_stack([w, x, y, z])
    return qt / np.linalg.norm(qt, axis=1, keepdims=True)


def contact_mode(scene, pos: np.ndarray, distance: float) -> np.ndarray:
    """Where the robot runs its contact controller: the planned contact point over the phantom
    (the depth's surface at least 1 mm above the table) and less than ``distance`` above it
    (vertical gap), shape (T,) bool. Without a scene or a phantom: nowhere."""
    if scene is None or not scene.has_phantom:
        return np.zeros(len(pos), dtype=bool)
    h = np.asarray(scene.surface_height(pos[:, :2]))
    return (h > scene.table_height + 1e-3) & (pos[:, 2] - h < distance)


def soft_directions(sim: SimModel, q: np.ndarray, cfg: RehearsalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The soft direction w (unit) and the two rank-one tendons' coefficients c, e at each
    configuration, (T, 7) each.

    With J the tactile frame's 6 x 7 Jacobian, u = (finger axis, 0) and the joint impedance's
    K = diag(kp), D = diag(kd): w = K^-1 J^T (J K^-1 J^T)^-1 u is the joint motion that moves
    the contact point one metre along the finger axis with no other motion of the tactile frame
    and the least spring energy. c = K w / sqrt(w^T K w) and e = D w / sqrt(w^T D w) make
    K - c c^T and D - e e^T: the same joint impedance in every other direction, none along w.
    """
    import mujoco

    m = sim.model
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tactile_contact")
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    jac, u = np.zeros((len(q), 6, 7)), np.zeros((len(q), 6))
    for i, qi in enumerate(q):
        d.qpos[sim.arm_qpos] = qi
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, site)
        jac[i, :3], jac[i, 3:] = jp[:, sim.arm_dof], jr[:, sim.arm_dof]
        u[i, :3] = d.site_xmat[site].reshape(3, 3)[:, 2]
    kq, dq = np.asarray(cfg.kp, dtype=float), np.asarray(cfg.kd, dtype=float)
    a = np.einsum("tij,j,tkj->tik", jac, 1.0 / kq, jac)  # J K^-1 J^T
    w = np.einsum("tji,tj->ti", jac, np.linalg.solve(a, u[..., None])[..., 0]) / kq
    ck = kq * w / np.sqrt(np.einsum("ti,ti->t", w, kq * w))[:, None]
    cd = dq * w / np.sqrt(np.einsum("ti,ti->t", w, dq * w))[:, None]
    return w / np.linalg.norm(w, axis=1, keepdims=True), ck, cd


def feedforward(sim: SimModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, stride: int = FK_STRIDE) -> np.ndarray:
    """Inverse-dynamics torques M(q) qdd + c(q, qd) of the planned motion without gravity
    (the robot compensates gravity itself), (T, 7); computed every ``stride`` rows and
    interpolated between."""
    import mujoco

    m = copy.deepcopy(sim.model)
    m.opt.gravity[:] = 0.0
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)  # no contacts or limits
    d = mujoco.MjData(m)
    n = len(q)
    idx = np.unique(np.r_[np.arange(0, n, max(1, stride)), n - 1])
    out = np.empty((len(idx), 7))
    for k, i in enumerate(idx):
        d.qpos[:], d.qvel[:], d.qacc[:] = 0.0, 0.0, 0.0
        d.qpos[sim.arm_qpos], d.qvel[sim.arm_dof], d.qacc[sim.arm_dof] = q[i], qd[i], qdd[i]
        mujoco.mj_inverse(m, d)
        out[k] = d.qfrc_inverse[sim.arm_dof]
    rows = np.arange(n)
    return np.column_stack([np.interp(rows, idx, out[:, j]) for j in range(7)])


def _runs(mask: np.ndarray) -> list[tuple[int, int, bool]]:
    """Maximal runs [a, b) of equal values of a bool array: (a, b, value)."""
    cut = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    edges = np.r_[0, cut, len(mask)]
    return [(int(a), int(b), bool(mask[a])) for a, b in zip(edges[:-1], edges[1:])]


def simulate_many(sims: list[SimModel], t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                  config: RehearsalConfig | None = None, threads: int = 1, scene=None) -> list[Trace]:
    """Rehearse one plan in several scenes (same size signature, e.g. a sweep) in parallel.

    ``scene`` is the scene the plan was made from (the depth's): where the planned contact
    point is within ``contact_distance`` of its phantom (:func:`contact_mode`) the robot runs
    the contact controller (``SimModel.contact_model``), elsewhere the joint impedance. The
    robot decides this from its plan and its own depth image, so the schedule is the same in
    every sweep case whatever the true skin.
    """
    import mujoco
    from mujoco import rollout

    cfg = config or RehearsalConfig()
    ctrl_q, q_all, qd_all, n_hold = _controls(sims[0], t, q, qd, cfg)
    n = len(q_all)
    pos, rot = tactile_frames(sims[0], q_all)
    mode = contact_mode(scene, pos, cfg.contact_distance)
    nu = sims[0].model.nu
    ctrl = np.zeros((n, nu + 7))  # controls, then the mocap frame's position and quaternion
    ctrl[:, :7] = ctrl_q
    ctrl[:, nu : nu + 3] = pos
    ctrl[:, nu + 3 :] = _quat(rot)
    if mode.any() and cfg.contact_feedforward > 0:  # kp ctrl: + tau_ff in contact mode
        rows = np.flatnonzero(mode)
        qdd = np.gradient(qd_all, cfg.timestep, axis=0)
        tau = feedforward(sims[0], q_all[rows], qd_all[rows], qdd[rows])
        ctrl[rows, :7] += cfg.contact_feedforward * tau / np.asarray(cfg.kp)
    kn, dn = normal_gains(cfg)
    # affine actuator: kn ctrl - kn len - dn vel = kn (0 - len) + dn (v_des - vel), ctrl = dn/kn v_des
    v_axis = np.einsum("ti,ti->t", np.gradient(pos, cfg.timestep, axis=0), rot[:, :, 2])
    ctrl[:, 7] = np.where(mode, dn / kn * v_axis, 0.0) if kn > 0 else 0.0
    spec = (mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
    datas = [mujoco.MjData(sims[0].model) for _ in range(max(1, min(threads, len(sims))))]
    state = np.stack([_initial_state(s, q[0]) for s in sims])
    # runs of one mode; contact runs cut into pieces of ``soften_update`` s, each with the
    # tendons of the planned configuration at its middle
    step = max(1, int(round(cfg.soften_update / cfg.timestep)))
    pieces = []
    for a, b, contact in _runs(mode):
        cuts = list(range(a, b, step)) + [b] if contact else [a, b]
        pieces += [(c0, c1, contact) for c0, c1 in zip(cuts[:-1], cuts[1:])]
    mids = [(c0 + c1) // 2 for c0, c1, contact in pieces if contact]
    soft = iter(zip(*soft_directions(sims[0], q_all[mids], cfg))) if mids else iter(())
    soft_dir = np.zeros((n, 7))
    parts = []
    for a, b, contact in pieces:
        if contact:
            w, ck, cd = next(soft)
            soft_dir[a:b] = w
            for s in sims:
                s.contact_model.wrap_prm[s.soft_wrap[0]] = ck
                s.contact_model.wrap_prm[s.soft_wrap[1]] = cd
            ctrl[a:b, 8] = q_all[a:b] @ ck
            ctrl[a:b, 9] = qd_all[a:b] @ cd
        models = [s.contact_model if contact else s.model for s in sims]
        st, sens = rollout.rollout(models, datas, state, np.broadcast_to(ctrl[a:b], (len(sims), b - a, ctrl.shape[1])),
                                   control_spec=int(spec))
        parts.append(sens)
        state = st[:, -1]
    sens = np.concatenate(parts, axis=1)
    return [_trace(s, sens[k, n_hold:], q_all[n_hold:], pos[n_hold:], rot[n_hold:], mode[n_hold:], soft_dir[n_hold:], cfg)
            for k, s in enumerate(sims)]


def simulate(sim: SimModel, t: np.ndarray, q: np.ndarray, qd: np.ndarray, config: RehearsalConfig | None = None,
             scene=None) -> Trace:
    """Rehearse one plan: t (K,), q and qd (K, 7) -> :class:`Trace` (``scene``: see :func:`simulate_many`)."""
    return simulate_many([sim], t, q, qd, config, scene=scene)[0]


def _norm(sd: np.ndarray, sl: slice) -> np.ndarray:
    return np.linalg.norm(sd[:, sl][:, 1:4], axis=1)  # [found, fx, fy, fz]


def _trace(sim: SimModel, sd: np.ndarray, q_des: np.ndarray, pos_des: np.ndarray, rot_des: np.ndarray,
           mode: np.ndarray, soft_dir: np.ndarray, cfg: RehearsalConfig) -> Trace:
    s = sim.sensors
    n = len(sd)
    q = np.column_stack([sd[:, s[f"q_panda_joint{i}"]][:, 0] for i in range(1, 8)])
    tau = np.column_stack([sd[:, s[f"tau_panda_joint{i}"]][:, 0] for i in range(1, 8)])
    zero = np.zeros(n)
    # what the skin exerts on the patch: the net contact force (normal and friction) of the
    # patch with the phantom and the table; the silicone spring behind it carries its axial part
    ind = sd[:, s["q_skin"]][:, 0]
    patch = _norm(sd, s["patch_table"])
    if "patch_phantom" in s:
        patch = patch + _norm(sd, s["patch_phantom"])
    finger = _norm(sd, s["phantom_panda_leftfinger"]) if "phantom_panda_leftfinger" in s else zero
    bodies = ROBOT_BODIES + ("tactile_patch",)
    table = np.column_stack([_norm(sd, s[f"table_{b}"]) for b in ROBOT_BODIES] + [_norm(sd, s["patch_table"])])
    phantom = np.column_stack(
        [(_norm(sd, s[f"phantom_{b}"]) if f"phantom_{b}" in s and b != "panda_leftfinger" else zero)
         for b in ROBOT_BODIES] + [zero]
    )
    return Trace(
        t=cfg.timestep * np.arange(n),
        q=q,
        q_des=q_des,
        tau=tau,
        contact=sd[:, s["contact_pos"]],
        contact_des=pos_des,
        axis_des=rot_des[:, :, 2],
        axis=sd[:, s["contact_axis"]],
        contact_mode=mode,
        soft_direction=soft_dir,
        normal_command=sd[:, s["normal_force"]][:, 0],
        patch_force=patch + finger,
        spring_force=sim.stiffness * ind,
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
