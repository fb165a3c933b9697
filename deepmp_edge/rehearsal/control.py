"""Execute a plan in MuJoCo: the robot's controller in free and contact mode, the rollout, the trace.

:func:`simulate_many` tracks the plan's 1 kHz trajectory (held at its first sample for
``settle`` s before, not measured, and at its last for ``settle`` s after): the joint impedance
in free mode and, where the planned contact point is near the depth's skin
(:func:`contact_mode`), the contact controller of :mod:`deepmp_edge.rehearsal.model` (the joint
impedance without its stiffness and damping along the finger axis, a force-limited spring along
that axis, the plan's inverse dynamics fed forward). The controls of every step are known in
advance, so each run of one mode (contact runs cut into ``soften_update`` pieces for the
rank-one tendons) runs inside MuJoCo (``mujoco.rollout``) without a Python step loop.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from deepmp_edge.rehearsal.config import RehearsalConfig
from deepmp_edge.rehearsal.model import ROBOT_BODIES, SimModel, normal_gains

__all__ = ["Trace", "Schedule", "schedule", "simulate", "simulate_many", "tactile_frames", "contact_mode", "soft_directions", "feedforward",
           "FK_STRIDE"]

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


def _span(idx: np.ndarray):
    """A slice for consecutive addresses (the arm's, in the rehearsal's model), else the array."""
    idx = np.asarray(idx)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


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
    qpos, arm, xpos, xmat = d.qpos, _span(sim.arm_qpos), d.site_xpos[site], d.site_xmat[site]
    for k, i in enumerate(idx):
        qpos[arm] = q[i]
        mujoco.mj_kinematics(m, d)
        pos[k], rot[k] = xpos, xmat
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
    d.qpos[:], d.qvel[:], d.qacc[:] = 0.0, 0.0, 0.0  # the patch spring at rest; mj_inverse writes none of them
    qpos, qvel, qacc, frc = d.qpos, d.qvel, d.qacc, d.qfrc_inverse
    arm, dof = _span(sim.arm_qpos), _span(sim.arm_dof)
    for k, i in enumerate(idx):
        qpos[arm], qvel[dof], qacc[dof] = q[i], qd[i], qdd[i]
        mujoco.mj_inverse(m, d)
        out[k] = frc[dof]
    rows = np.arange(n)
    return np.column_stack([np.interp(rows, idx, out[:, j]) for j in range(7)])


def _runs(mask: np.ndarray) -> list[tuple[int, int, bool]]:
    """Maximal runs [a, b) of equal values of a bool array: (a, b, value)."""
    cut = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    edges = np.r_[0, cut, len(mask)]
    return [(int(a), int(b), bool(mask[a])) for a, b in zip(edges[:-1], edges[1:])]


@dataclass(frozen=True)
class Schedule:
    """What the robot runs for one plan, whatever the scene it meets (shared by sweep cases).

    Attributes
    ----------
    ctrl : (N, nu + 7) rollout controls (actuators, then the mocap frame's position and
        quaternion), pre-hold, plan and post-hold at 1 kHz
    q_des : (N, 7) rad;  pos, rot : (N, 3), (N, 3, 3) the planned tactile frames
    mode : (N,) bool, contact mode;  soft_dir : (N, 7) the soft direction (0 in free mode)
    pieces : tuple of (a, b, contact, k): rows [a, b) in one mode; ``k`` indexes ``soft_k`` /
        ``soft_d`` (the rank-one tendons' coefficients of the piece), -1 in free mode
    soft_k, soft_d : (P, 7);  n_hold : rows of the pre-hold (not measured)
    """

    ctrl: np.ndarray
    q_des: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    mode: np.ndarray
    soft_dir: np.ndarray
    pieces: tuple
    soft_k: np.ndarray
    soft_d: np.ndarray
    n_hold: int


def schedule(sim: SimModel, t: np.ndarray, q: np.ndarray, qd: np.ndarray, config: RehearsalConfig | None = None,
             scene=None) -> Schedule:
    """The controls of a plan (t (K,), q and qd (K, 7)) in the rehearsal's model ``sim``.

    ``scene`` is the scene the plan was made from (the depth's): where the planned contact
    point is within ``contact_distance`` of its phantom (:func:`contact_mode`) the robot runs
    the contact controller (``SimModel.contact_model``), elsewhere the joint impedance. The
    robot decides this from its plan and its own depth image, so the schedule is the same in
    every sweep case whatever the true skin (and depends on ``sim`` only through the robot's
    kinematics and dynamics, the same in every case).
    """
    cfg = config or RehearsalConfig()
    ctrl_q, q_all, qd_all, n_hold = _controls(sim, t, q, qd, cfg)
    n = len(q_all)
    pos, rot = tactile_frames(sim, q_all)
    mode = contact_mode(scene, pos, cfg.contact_distance)
    nu = sim.model.nu
    ctrl = np.zeros((n, nu + 7))  # controls, then the mocap frame's position and quaternion
    ctrl[:, :7] = ctrl_q
    ctrl[:, nu : nu + 3] = pos
    ctrl[:, nu + 3 :] = _quat(rot)
    if mode.any() and cfg.contact_feedforward > 0:  # kp ctrl: + tau_ff in contact mode
        rows = np.flatnonzero(mode)
        qdd = np.gradient(qd_all, cfg.timestep, axis=0)
        tau = feedforward(sim, q_all[rows], qd_all[rows], qdd[rows])
        ctrl[rows, :7] += cfg.contact_feedforward * tau / np.asarray(cfg.kp)
    kn, dn = normal_gains(cfg)
    # affine actuator: kn ctrl - kn len - dn vel = kn (0 - len) + dn (v_des - vel), ctrl = dn/kn v_des
    v_axis = np.einsum("ti,ti->t", np.gradient(pos, cfg.timestep, axis=0), rot[:, :, 2])
    ctrl[:, 7] = np.where(mode, dn / kn * v_axis, 0.0) if kn > 0 else 0.0
    # runs of one mode; contact runs cut into pieces of ``soften_update`` s, each with the
    # tendons of the planned configuration at its middle
    step = max(1, int(round(cfg.soften_update / cfg.timestep)))
    cut = []
    for a, b, contact in _runs(mode):
        cuts = list(range(a, b, step)) + [b] if contact else [a, b]
        cut += [(c0, c1, contact) for c0, c1 in zip(cuts[:-1], cuts[1:])]
    mids = [(c0 + c1) // 2 for c0, c1, contact in cut if contact]
    if mids:
        w, ck, cd = soft_directions(sim, q_all[mids], cfg)
    else:
        w = ck = cd = np.zeros((0, 7))
    soft_dir = np.zeros((n, 7))
    pieces, k = [], 0
    for a, b, contact in cut:
        if contact:
            soft_dir[a:b] = w[k]
            ctrl[a:b, 8] = q_all[a:b] @ ck[k]
            ctrl[a:b, 9] = qd_all[a:b] @ cd[k]
            pieces.append((a, b, True, k))
            k += 1
        else:
            pieces.append((a, b, False, -1))
    return Schedule(ctrl, q_all, pos, rot, mode, soft_dir, tuple(pieces), ck, cd, n_hold)


def simulate_many(sims: list[SimModel], t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                  config: RehearsalConfig | None = None, threads: int = 1, scene=None,
                  plan: Schedule | None = None) -> list[Trace]:
    """Rehearse one plan in several scenes (same size signature, e.g. a sweep) in parallel.

    ``scene``: see :func:`schedule`; ``plan``, the plan's :class:`Schedule` if already made
    (a sweep makes it once for all its cases; else it is made here from ``sims[0]``). With
    ``threads`` > 1 the cases run in that many threads, each case's pieces one after the other
    in its own thread (MuJoCo's rollout releases the GIL): no hand-over between the cases at
    every piece, which on a loaded machine cost more wall time than the pieces themselves.
    """
    cfg = config or RehearsalConfig()
    sc = plan if plan is not None else schedule(sims[0], t, q, qd, cfg, scene)
    workers = max(1, min(threads, len(sims)))
    if workers == 1:
        sens = [_rollout(s, sc, q[0]) for s in sims]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers) as pool:
            sens = list(pool.map(lambda s: _rollout(s, sc, q[0]), sims))
    h = sc.n_hold
    return [_trace(s, sd[h:], sc.q_des[h:], sc.pos[h:], sc.rot[h:], sc.mode[h:], sc.soft_dir[h:], cfg)
            for s, sd in zip(sims, sens)]


def _rollout(sim: SimModel, sc: Schedule, q0: np.ndarray) -> np.ndarray:
    """Sensor data (N, nsensordata) of one case: the schedule's pieces, each one MuJoCo rollout
    (its own data; the arguments checked here once: C-contiguous float64 of the right shapes)."""
    import mujoco
    from mujoco import rollout

    spec = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
    ctrl, n = sc.ctrl, len(sc.ctrl)
    data = [mujoco.MjData(sim.model)]
    state = _initial_state(sim, q0)[None]
    nstate, nsens = state.shape[1], sim.model.nsensordata
    free, contact_model = [sim.model], [sim.contact_model]
    wrap_k, wrap_d = sim.soft_wrap
    sens = np.empty((1, n, nsens))
    with rollout.Rollout(nthread=0) as pool:
        for a, b, contact, k in sc.pieces:
            if contact:
                sim.contact_model.wrap_prm[wrap_k] = sc.soft_k[k]
                sim.contact_model.wrap_prm[wrap_d] = sc.soft_d[k]
            st = np.empty((1, b - a, nstate))
            pool.rollout(contact_model if contact else free, data, state, ctrl[None, a:b], control_spec=spec,
                         skip_checks=True, nstep=b - a, state=st, sensordata=sens[:, a:b])
            state = np.ascontiguousarray(st[:, -1])
    return sens[0]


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
