"""The safety stage's internals beside the implementations they replace, for ``bench latency``:
the sphere tier vs the box filter, batched vs pinocchio forward kinematics and contact-speed
Jacobians, the cached vs rebuilt ProMP basis (pinocchio imported inside the reference
implementations, as everywhere in the runtime), stages 4-5 with safety.topp vs toppra."""

from __future__ import annotations

import numpy as np

from deepmp_edge.bench.latency_options import LatencyOptions
from deepmp_edge.bench.timing import percentiles, time_pair
from deepmp_edge.core import promp
from deepmp_edge.core.robot import load_panda
from deepmp_edge.safety.collision import check_collisions
from deepmp_edge.safety.report import SafetyReport
from deepmp_edge.safety.retime import _run_retime, contact_speed_profile
from deepmp_edge.safety.robot_geometry import joint_poses

__all__ = ["safety_internals"]


def _pinocchio_joint_poses(q: np.ndarray) -> np.ndarray:
    """The previous forward kinematics of stage 3: one pinocchio call per configuration."""
    import pinocchio as pin

    model = load_panda().model
    data = model.createData()
    out = np.empty((len(q), 8, 4, 4))
    out[:, 0] = np.eye(4)
    for k, qk in enumerate(q):
        pin.forwardKinematics(model, data, qk)
        for j in range(1, 8):
            out[k, j] = data.oMi[j].homogeneous
    return out


def _pinocchio_contact_speed(weights: np.ndarray, cfg, s: np.ndarray) -> np.ndarray:
    """The previous |dp/ds| of stage 4: a pinocchio frame Jacobian per phase."""
    import pinocchio as pin

    panda = load_panda()
    model, data = panda.model, panda.model.createData()
    q = promp.weights_to_trajectory(weights, cfg, z=s)
    dq = promp.weights_to_trajectory(weights, cfg, z=s, order=1)
    out = np.empty(len(s))
    for i in range(len(s)):
        jac = pin.computeFrameJacobian(model, data, q[i], panda.contact_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        out[i] = np.linalg.norm(jac[:3] @ dq[i])
    return out


def safety_internals(weights: np.ndarray, cfg, scene, config, opts: LatencyOptions) -> dict:
    """Stage internals beside the implementation they replace, timed alternately in one run:
    stage 3 with the sphere tier vs the previous box filter (both ending in fcl), the batched
    forward kinematics vs a pinocchio call per pose, the batched contact-speed Jacobian vs
    pinocchio's per phase, stages 4-5 with our TOPP-RA vs toppra, the cached ProMP grid basis vs
    rebuilding it."""
    runs = max(5, opts.plan_runs)
    out: dict = {}
    reports = {}

    def stage3(tiers: str):
        def run():
            rep = SafetyReport("rtp", config.to_dict())
            reports[tiers] = (check_collisions(weights, cfg, scene, "rtp", config, rep, tiers=tiers), rep)
        return run

    a, b = time_pair(stage3("spheres"), stage3("boxes"), runs, 1)
    col, rep = reports["spheres"]
    same = [c.name for c in rep.checks] == [c.name for c in reports["boxes"][1].checks]
    out["collision"] = {"new": percentiles(a), "previous": percentiles(b), "check_poses": col.n_checks,
                        "tier_two": col.tier_two, "same_checks": same,
                        "new_label": "sphere tier + fcl where a bound comes within 2 mm",
                        "previous_label": "every vertex posed, box filter + fcl"}
    q = col.q
    a, b = time_pair(lambda: joint_poses(q), lambda: _pinocchio_joint_poses(q), runs, 1)
    out["forward_kinematics"] = {"new": percentiles(a), "previous": percentiles(b), "poses": int(len(q)),
                                 "new_label": "batched numpy", "previous_label": "pinocchio per pose"}
    grid = np.linspace(0.0, 1.0, config.retime_grid)
    a, b = time_pair(lambda: contact_speed_profile(weights, cfg, grid), lambda: _pinocchio_contact_speed(weights, cfg, grid), runs, 1)
    out["contact_speed"] = {"new": percentiles(a), "previous": percentiles(b), "phases": int(len(grid)),
                            "new_label": "batched Jacobian", "previous_label": "pinocchio Jacobian per phase"}
    sd_new, sd_ref = {}, {}

    def retime(reference: bool, out: dict):
        def run():
            res = _run_retime(weights, cfg, col.phases, col.contact_gap, config, load_panda().limits, col.poses,
                              reference=reference)
            out["duration"] = float(res.result.t[-1]) if res.result is not None else None
        return run

    a, b = time_pair(retime(False, sd_new), retime(True, sd_ref), runs, 1)
    out["retime"] = {"new": percentiles(a), "previous": percentiles(b), "grid": int(config.retime_grid),
                     "duration_s": sd_new["duration"], "previous_duration_s": sd_ref["duration"],
                     "new_label": "stages 4-5, numpy TOPP-RA (safety.topp)", "previous_label": "stages 4-5, toppra"}
    z = promp.phase(cfg.n_samples)
    a, b = time_pair(lambda: promp.basis_on_grid(cfg, cfg.n_samples), lambda: promp.basis(z, cfg), runs * 10, 1)
    out["promp_basis"] = {"new": percentiles(a), "previous": percentiles(b), "samples": int(cfg.n_samples),
                          "new_label": "cached per (config, grid)", "previous_label": "rebuilt per call"}
    return out
