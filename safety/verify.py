"""Stage 6: independent re-check of the final 1 kHz trajectory (pinocchio + coal).

Nothing here reuses stages 2-5: limits are checked on finite differences of the positions only
(velocity, acceleration, jerk at 1 kHz against the full Franka limits), collisions with coal
through ``pinocchio.computeCollisions`` on a GeometryModel that adds the table (a box whose top
is the table plane) and the phantom (a coal BVH of the scene mesh), each pair carrying its
clearance as coal's security margin, so "collision" means "closer than the clearance".

Check samples are spaced so that no robot point moves more than ``verify_step`` between two,
from a configuration-independent bound: a point moved by joint j lies within R_j (the sum of the
kinematic chain's link offsets after j plus the farthest geometry vertex from joint 7) of its
axis. Margins are the clearances minus stage 3's ``check_step`` (what stage 3 guarantees between
its own checks). Why this grid: the re-check must hold between its samples too; with samples
``verify_step`` apart every clearance holds there up to ``clearance - check_step - verify_step / 2``,
and the bound needs no kinematics of its own (nothing from stages 3-5), so the grid is as
independent as the check. A broadphase of stage 6's own (:mod:`deepmp_edge.safety.coal_model`:
one ball per geometry object, the table as a half-space, the phantom as its box) drops, per
sample, the pairs whose ball bound exceeds the pair's security margin by 1 mm; coal decides
every other pair, as ``computeCollisions`` would (a test compares them). The broadphase's
placements come from one batched forward-kinematics pass over the check samples
(:func:`deepmp_edge.safety.robot_geometry.joint_poses`); pinocchio recomputes the placement at
every sample coal checks, at the first and the last, and any difference above
``FK_TOLERANCE`` is a bug (an exception, no plan), so coal's placements stay pinocchio's own.

Contact rules: the tactile finger lifted back along its approach axis by the indentation limit
must not intersect the phantom (no point deeper than the limit); for RTP the tactile finger must
not touch it before the final contact window; the contact point's depth (WPP: along the path,
within [-lift, limit]; RTP: at the end) is its distance below the plane of the triangle that a
vertical ray through it hits (depth along the skin's normal).

:class:`VerifyStage` is stage 6 behind the stages' interface (:mod:`deepmp_edge.safety.findings`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from deepmp_edge.core.joints import CONTROL_RATE_HZ, N_JOINTS
from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.core.robot import load_panda
from deepmp_edge.core.validate import as_array

from deepmp_edge.safety.coal_model import _broadphase, _geometry
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.findings import Draft, Findings, StageOutcome, record
from deepmp_edge.safety.ray_depth import normal_depth, vertical_depth
from deepmp_edge.safety.report import SafetyReport, VerificationRefusal
from deepmp_edge.safety.robot_geometry import joint_poses, robot_geometry
from deepmp_edge.safety.scene import Scene

__all__ = ["VerifyStage", "verify_plan", "vertical_depth", "normal_depth"]

#: Relative slack on the finite-difference limit checks (floating point only).
FD_SLACK = 1e-9


#: Contact rules: RTP may touch in its final window; WPP along the whole path (within the lift
#: limit); a transfer (between two contacts, no model) in its first and final windows.
TASKS = ("rtp", "wpp", "transfer")


@lru_cache(maxsize=1)
def _reach_bounds() -> np.ndarray:
    """R_j (7,): configuration-independent bound on a moved point's distance from joint j."""
    panda = load_panda()
    geo = robot_geometry()
    offs = [np.linalg.norm(panda.model.jointPlacements[j].translation) for j in range(1, 8)]
    tool = max(np.linalg.norm(v, axis=1).max() for g, v in enumerate(geo.vertices) if geo.joints[g] == 7)
    return np.array([sum(offs[j + 1 :]) + tool for j in range(7)])


def verify_plan(
    plan: dict | tuple,
    scene: Scene,
    task: str,
    config: SafetyConfig,
    start_state: np.ndarray,
    report: SafetyReport | None = None,
) -> SafetyReport:
    """Re-check a final 1 kHz trajectory; raise :class:`VerificationRefusal` on any failure.

    Parameters
    ----------
    plan : dict with ``t`` (K,) and ``q`` (K, 7) arrays, a plan dict as written by
        :func:`deepmp_edge.safety.plan_io.write_plan` (``points``), or a tuple ``(t, q)``.
    scene : Scene
    task : 'rtp' or 'wpp'
    start_state : array, shape (7,)
    report : SafetyReport, optional
        Checks are appended to it (a new report otherwise).

    Returns
    -------
    report : SafetyReport with ``passed`` True.
    """
    outcome = _run_verify(plan, scene, task, config, start_state)
    start = as_array("start_state", start_state, shape=(N_JOINTS,))
    rep = report if report is not None else SafetyReport(task, config.to_dict(), start.tolist())
    record(outcome, rep)
    rep.passed = True
    rep.reason = None
    return rep


@dataclass(frozen=True)
class VerifyStage:
    """Stage 6 on the retimed 1 kHz trajectory, from the robot's state (no result)."""

    name: ClassVar[str] = "verify"

    def run(self, draft: Draft) -> StageOutcome:
        return _run_verify((draft.retime.t, draft.retime.q), draft.scene, draft.task, draft.config, draft.start_state)


def _run_verify(plan, scene: Scene, task: str, config: SafetyConfig, start_state) -> StageOutcome:
    import pinocchio as pin

    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    t, q = _arrays(plan)
    start = as_array("start_state", start_state, shape=(N_JOINTS,))
    found = Findings()
    panda = load_panda()
    lim = panda.limits
    dt = 1.0 / CONTROL_RATE_HZ
    fails: list[str] = []

    def check(name, value, limit, ok, detail=""):
        found.add(f"verify.{name}", value, limit, ok, detail)
        if not ok:
            fails.append(f"{name} {value:.4g} vs limit {limit:.4g}" + (f" ({detail})" if detail else ""))

    # timing and limits from positions only
    steps = np.diff(t)
    check("sample_period", float(np.max(np.abs(steps - dt))) if len(steps) else np.inf, 1e-6, len(steps) > 2
          and bool(np.max(np.abs(steps - dt)) <= 1e-6), "max |dt - 1 ms|, s")
    check("start_state", float(np.max(np.abs(q[0] - start))), config.start_tolerance,
          bool(np.max(np.abs(q[0] - start)) <= config.start_tolerance), "max |q(0) - start|, rad")
    low = float(np.min(q - lim.lower))
    high = float(np.min(lim.upper - q))
    check("position", min(low, high), 0.0, min(low, high) >= 0, "smallest distance to a position limit, rad")
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    for name, x, limit in (("velocity", v, lim.velocity), ("acceleration", a, lim.acceleration), ("jerk", j, lim.jerk)):
        r = float(np.max(np.abs(x) / limit)) if len(x) else 0.0
        check(f"{name}_ratio", r, 1.0, r <= 1.0 + FD_SLACK, f"max |finite-difference {name}| / Franka limit")
    end_v = float(max(np.abs(v[0]).max(), np.abs(v[-1]).max()))
    end_a = float(max(np.abs(a[0]).max(), np.abs(a[-1]).max()))
    check("end_velocity", end_v, 1e-3, end_v <= 1e-3, "max |qdot| over the first and last step, rad/s")
    check("end_acceleration", end_a, 0.5, end_a <= 0.5, "max |qddot| at the first and last step, rad/s^2")

    # collision and contact with coal
    sel = _check_samples(q, config.verify_step)
    window_start = 1.0 - config.rtp_contact_window
    phase = _arc_phase(q)
    gm, pairs, n_main, n_tact, lifted, phantom, template, margins, geo_names = _verify_model(scene, config)
    gd = template.copy()  # a fresh GeometryData per call, its security margins already set
    data = panda.model.createData()
    first_hit: dict[str, tuple[int, str]] = {}
    lift_ids = list(lifted)
    touch_ids = np.arange(n_main, n_main + n_tact)
    # which pairs coal must see at which sample: a conservative broadphase of our own (one ball
    # per geometry object); every pair it keeps is decided by coal with its security margin
    oMi, approach = _placements(q[sel])  # [S, 8, 4, 4], [S, 3]; checked against pinocchio below
    near = _broadphase(gm, scene, oMi, -config.indentation_limit * approach, lift_ids, margins)  # [S, P]
    ph = phase[sel]
    allow = (task == "wpp") | (ph >= window_start) | ((task == "transfer") & (ph <= 1 - window_start))
    near[np.ix_(allow, touch_ids)] = False  # the touch-window pairs are off where touching is allowed
    rows, cols = np.nonzero(near)
    starts = np.flatnonzero(np.r_[True, np.diff(rows) > 0]).tolist() if len(rows) else []
    bounds = zip(starts, starts[1:] + [len(rows)])
    rows, cols, samples = rows.tolist(), cols.tolist(), sel.tolist()  # Python ints: the loop's per-item cost
    seen, seen_placement, seen_axis, axis_at = [], [], [], []  # pinocchio's, compared after the loop
    n_first_lifted = n_main + n_tact
    model, oMi_pin, oMg, collide = panda.model, data.oMi, gd.oMg, pin.computeCollision
    for b0, b1 in bounds:  # the samples with a near pair, each with its pairs (sorted)
        n, pair_ids = rows[b0], cols[b0:b1]
        k = samples[n]
        pin.forwardKinematics(model, data, q[k])
        seen.append(n)
        seen_placement.append(oMi_pin[7].homogeneous)
        pin.updateGeometryPlacements(model, data, gm, gd)
        if lift_ids and pair_ids[-1] >= n_first_lifted:  # a lifted-finger pair is near
            # lift the tactile finger back along its approach axis (the skin's normal when it
            # presses straight): touching the phantom then means deeper than the limit
            axis = pin.updateFramePlacement(model, data, panda.contact_frame).rotation[:, 2]
            axis_at.append(n)
            seen_axis.append(axis)
            shift = -config.indentation_limit * axis
            for i in pair_ids:  # the lifted copies coal will see, in the world frame:
                if i >= n_first_lifted:  # oMg <- T(lift) * oMg, i.e. its translation moved by the lift
                    placed = oMg[lift_ids[i - n_first_lifted]]  # (the rotation times the identity is itself)
                    placed.translation = placed.translation + shift
        for i in pair_ids:
            if not collide(gm, gd, i):
                continue
            cp = gm.collisionPairs[i]
            if i < n_main:
                kind = pairs[i][3]
            elif i < n_main + n_tact:
                kind = "early_touch"
            else:
                kind = "indentation"
            first_hit.setdefault(kind, (int(k), f"{geo_names[cp.first]} x {geo_names[cp.second]}"))
    if seen:  # the broadphase's placements are pinocchio's wherever coal looked
        _same_placement(np.array(seen_placement), oMi[seen, 7])
    if seen_axis:
        _same_placement(np.array(seen_axis), approach[axis_at])
    for kind in ("table", "phantom", "self") + (("indentation",) if scene.has_phantom else ()) + (
            ("early_touch",) if scene.has_phantom and task in ("rtp", "transfer") else ()):
        hit = first_hit.get(kind)
        detail = f"coal at {len(sel)} samples" + ("" if hit is None else f"; {hit[1]} at t = {t[hit[0]]:.3f} s")
        check(f"collision.{kind}", 0.0 if hit is None else 1.0, 0.0, hit is None, detail)
    if scene.has_phantom:
        if task == "wpp":  # at every check sample: from the placements compared with pinocchio above
            ft = np.asarray(panda.model.frames[panda.contact_frame].placement.translation)
            tip = oMi[:, 7, :3, :3] @ ft + oMi[:, 7, :3, 3]
        else:
            tip = _contact_points(q, np.array([0, len(q) - 1]) if task == "transfer" else np.array([len(q) - 1]))
        d = normal_depth(tip, scene.phantom_vertices, scene.phantom_faces, scene.table_height)
        check("contact.depth", float(d.max()), config.indentation_limit, bool(d.max() <= config.indentation_limit),
              "contact-point depth below the surface along the hit triangle's normal (ray cast), m")
        if task == "wpp":
            check("contact.lift", float(-d.min()), config.wpp_max_lift, bool(-d.min() <= config.wpp_max_lift),
                  "contact point height above the surface along the path, m")
    if fails:
        found.refuse(VerificationRefusal, fails[0])
    return found.outcome(None)



@lru_cache(maxsize=4)
def _verify_model(scene: Scene, config: SafetyConfig) -> tuple:
    """:func:`coal_model._geometry`'s model and pairs, with a GeometryData whose security
    margins are the pairs' clearances (copied per call), those margins (P,) and the geometry
    names: built once per (scene, config), as the model is (reading and writing 88 margins
    through the bindings cost 0.45 ms a call)."""
    import pinocchio as pin

    gm, pairs, n_main, n_tact, lifted, phantom = _geometry(scene, config)
    gd = pin.GeometryData(gm)
    for i, (_, _, margin, _) in enumerate(pairs):
        gd.collisionRequests[i].security_margin = margin
    margins = np.array([gd.collisionRequests[i].security_margin for i in range(len(gm.collisionPairs))])
    margins.setflags(write=False)
    names = tuple(o.name for o in gm.geometryObjects)
    return gm, pairs, n_main, n_tact, lifted, phantom, gd, margins, names


def _arrays(plan) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(plan, tuple):
        t, q = plan
    elif isinstance(plan, dict) and "points" in plan:
        pts = plan["points"]
        q = np.array([p["positions"] for p in pts], dtype=float)
        t = np.array([p["time_from_start"]["secs"] + 1e-9 * p["time_from_start"]["nsecs"] for p in pts])
    elif isinstance(plan, dict):
        t, q = plan["t"], plan["q"]
    else:
        raise ValueError(f"plan: expected a plan dict or (t, q), got {type(plan).__name__}")
    q = as_array("plan q", q, shape=(None, N_JOINTS))
    t = as_array("plan t", t, shape=(len(q),))
    if len(q) < 4:
        raise ValueError(f"plan: expected at least 4 points, got {len(q)}")
    return t, q


#: Largest difference (m, and unit-vector components) allowed between the batched placements
#: of the broadphase and pinocchio's (floating point only; anything more is a bug).
FK_TOLERANCE = 1e-9


def _placements(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """base <- joint placements (S, 8, 4, 4) and the contact frame's approach axis (S, 3) for the
    broadphase, batched (one numpy product per joint for all samples instead of a pinocchio call
    per sample). Every sample that coal checks recomputes its placement with pinocchio and is
    compared with these (:func:`_same_placement`), as are the first and last samples here."""
    import pinocchio as pin

    panda = load_panda()
    oMi = joint_poses(q)
    frame = np.asarray(panda.model.frames[panda.contact_frame].placement.homogeneous)
    if panda.model.frames[panda.contact_frame].parentJoint != 7:
        raise RuntimeError("the contact frame is expected on joint 7")
    approach = oMi[:, 7, :3, :3] @ frame[:3, 2]
    data = panda.model.createData()
    for n in {0, len(q) - 1}:
        pin.forwardKinematics(panda.model, data, q[n])
        for j in range(8):
            _same_placement(data.oMi[j].homogeneous, oMi[n, j])
        _same_placement(pin.updateFramePlacement(panda.model, data, panda.contact_frame).rotation[:, 2], approach[n])
    return oMi, approach


def _same_placement(reference: np.ndarray, batched: np.ndarray) -> None:
    """Raise if the batched placement differs from pinocchio's by more than ``FK_TOLERANCE``."""
    if not np.abs(np.asarray(reference) - batched).max() <= FK_TOLERANCE:
        raise RuntimeError("stage 6: the broadphase's batched placements disagree with pinocchio")


def _check_samples(q: np.ndarray, step: float) -> np.ndarray:
    """Indices such that no robot point moves more than ``step`` between two (plus the last)."""
    moves = np.abs(np.diff(q, axis=0)) @ _reach_bounds()  # [K-1] displacement bound per sample
    cum = np.concatenate([[0.0], np.cumsum(moves)])
    idx = unique_sorted(np.searchsorted(cum, np.arange(0.0, cum[-1] + step, step), side="right") - 1)
    return unique_sorted(np.concatenate([idx, [len(q) - 1]]))


def _arc_phase(q: np.ndarray) -> np.ndarray:
    """Normalised joint-space arc length, 0 to 1: the phase of each sample for the contact window."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    return arc / arc[-1] if arc[-1] > 0 else np.zeros(len(q))


def _contact_points(q: np.ndarray, idx: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    panda = load_panda()
    data = panda.model.createData()
    out = np.empty((len(idx), 3))
    for n, k in enumerate(idx):
        pin.framesForwardKinematics(panda.model, data, q[k])
        out[n] = data.oMf[panda.contact_frame].translation
    return out
