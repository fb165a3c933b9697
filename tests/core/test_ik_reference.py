"""The inverse kinematics against the straightforward damped-least-squares loop it was made
faster from (one kinematics pass per iteration, Cholesky solves instead of np.linalg's): the
same postures to rounding, the same failures."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics, load_panda


def reference_ik(position, axis=None, rotation=None, q0=HOME, *, tol=1e-4, max_iter=300, damping=1e-3,
                 margin=0.03, rest_gain=0.0):
    """The previous implementation, kept as the reference: returns q, or None where it fails."""
    panda = load_panda()
    model, data, fid = panda.model, panda.model.createData(), panda.contact_frame
    z_des = None if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
    lo, hi = panda.limits.lower + margin, panda.limits.upper - margin
    q = np.clip(np.array(q0, dtype=float), lo, hi)
    rest = q.copy()
    err_before = np.inf
    for it in range(max_iter):
        pin.framesForwardKinematics(model, data, q)
        m = data.oMf[fid]
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        rows, errs = [jac[:3]], [position - m.translation]
        if z_des is not None:
            xy = m.rotation[:, :2].T
            errs.append(xy @ np.cross(m.rotation[:, 2], z_des))
            rows.append(xy @ jac[3:])
        elif rotation is not None:
            errs.append(m.rotation @ pin.log3(m.rotation.T @ rotation))
            rows.append(jac[3:])
        e = np.concatenate(errs)
        err = float(np.linalg.norm(e[:3]) + (np.linalg.norm(e[3:]) if len(e) > 3 else 0.0))
        if err < tol:
            return q
        if it % 20 == 19:
            if err > 0.8 * err_before:
                return None
            err_before = err
        j = np.vstack(rows)
        jjt = j @ j.T
        dq = j.T @ np.linalg.solve(jjt + damping * np.eye(len(e)), e)
        if rest_gain > 0:
            r = rest_gain * (rest - q)
            dq += r - j.T @ np.linalg.solve(jjt, j @ r)
        step = np.max(np.abs(dq))
        if step > 0.2:
            dq *= 0.2 / step
        q = np.clip(q + dq, lo, hi)
    return None


def _cases(n: int, seed: int):
    """Targets reached by a random posture near HOME, seeds a perturbation away from it."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q_true = HOME + rng.normal(0.0, 0.35, 7)
        p, r = forward_kinematics(q_true)
        seed_q = q_true + rng.normal(0.0, 0.08, 7)
        yield p, r, seed_q


@pytest.mark.parametrize("task", ["position", "axis", "rotation"])
@pytest.mark.parametrize("rest_gain", [0.0, 0.5])
def test_ik_gives_the_reference_loops_postures(task, rest_gain):
    worst, solved = 0.0, 0
    for p, r, seed_q in _cases(12, seed=17 + int(10 * rest_gain)):
        kw = {"axis": r[:, 2]} if task == "axis" else {"rotation": r} if task == "rotation" else {}
        ref = reference_ik(p, q0=seed_q, rest_gain=rest_gain, **kw)
        try:
            q = inverse_kinematics(p, q0=seed_q, rest_gain=rest_gain, **kw)
        except IKError:
            q = None
        assert (q is None) == (ref is None)
        if q is not None:
            solved += 1
            worst = max(worst, float(np.max(np.abs(q - ref))))
    assert solved >= 8  # the comparison is about solutions, most cases must have one
    assert worst < 1e-9


def test_ik_fails_where_the_reference_fails_on_unreachable_targets():
    for p in (np.array([1.5, 0.0, 0.3]), np.array([0.0, 0.0, -0.4])):
        assert reference_ik(p, axis=[0.0, 0.0, -1.0], rest_gain=0.5) is None
        with pytest.raises(IKError):
            inverse_kinematics(p, axis=[0.0, 0.0, -1.0], rest_gain=0.5)
