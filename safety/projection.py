"""Stage 2: the closest trajectory inside the joint limits, a QP on the ProMP weights (CasADi).

For joint j with weights w_j (N,), the trajectory q_j = Phi w_j is linear in them, so

.. math::

    \\min_{w_j} \\; \\|\\Phi (w_j - w_j^0)\\|^2 + \\lambda \\|w_j - w_j^0\\|^2
    \\quad \\text{s.t.} \\quad l_j + m \\le \\Psi_G w_j \\le u_j - m, \\qquad \\psi(0)^T w_j = q_j^{start}

with Phi the basis at the trajectory's T samples (the trajectory-space norm), lambda the ProMP
ridge (strict convexity), Psi_G the basis on a uniform phase grid of G points and m the position
margin. Joints are independent (block-diagonal objective and constraints), so only the joints
that leave the band are solved, each as an N-variable QP with CasADi's ``conic`` interface and
the qpOASES solver shipped in the casadi wheel.

Between two grid points a distance dz apart the curve can exceed the larger grid value by at
most dz^2 / 8 * max|q''| (a bound on the second derivative), and since the basis sums to one,
q'' = sum_i (w_i - c) psi_i'' for any constant c, so

.. math::

    \\max |q_j''| \\le L_2 \\max_i |w_{j,i} - \\bar w_j|, \\qquad L_2 = \\max_z \\sum_i |\\psi_i''(z)|.

The grid is doubled until this excursion bound is below half the margin for every joint, so the
trajectory keeps at least m/2 from every limit at every instant, not only at the grid points.
Constraining the weights themselves (sufficient by the convex-combination property) was
measured on a reach pushed 0.02 rad past joint 7's limit: correction 0.11 rad against 0.036 rad
for the grid with the default basis (h = 0.0102), 0.58 against 0.043 rad with the reference
basis (h = 0.07, weights spanning +-35 rad): the grid is used.

:class:`ProjectionStage` is stage 2 behind the stages' interface (:mod:`deepmp_edge.safety.findings`).
"""

from __future__ import annotations

import io
import os
import sys
from contextlib import contextmanager, redirect_stdout
from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.errors import Refusal

from deepmp_edge.safety.findings import Draft, Findings, StageOutcome
from deepmp_edge.safety.report import JointLimitRefusal

__all__ = ["ProjectionResult", "ProjectionStage", "project_weights", "solve_joint_qp", "curvature_constant", "QPError"]

MAX_GRID_DOUBLINGS = 3


class QPError(Refusal):
    """The QP solver reported failure (infeasible or not converged)."""


@dataclass(frozen=True)
class ProjectionResult:
    """Outcome of the joint-limit projection.

    Attributes
    ----------
    weights : array, shape (7 * N,)
    projected_joints : tuple of int
        0-based joints the QP changed (empty: the input was already inside).
    max_correction : float
        Largest joint change over the T samples, rad.
    grid : int
        Constraint grid size used.
    excursion_bound : array, shape (7,)
        Bound on how far each joint can go past its grid values between grid points, rad.
    min_distance : array, shape (7,)
        Smallest distance to a limit on the grid, minus the excursion bound (a certified
        lower bound at every instant), rad.
    """

    weights: np.ndarray
    projected_joints: tuple
    max_correction: float
    grid: int
    excursion_bound: np.ndarray
    min_distance: np.ndarray


@lru_cache(maxsize=16)
def curvature_constant(config: ProMPConfig) -> float:
    """L2 = max over phase of sum_i |psi_i''(z)| (on a 20 001-point grid)."""
    return float(np.abs(promp.basis(np.linspace(0.0, 1.0, 20001), config, order=2)).sum(axis=1).max())


@lru_cache(maxsize=16)
def _matrices(config: ProMPConfig, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    phi = promp.basis_matrix(config)  # [T, N]
    hess = 2.0 * (phi.T @ phi + config.ridge * np.eye(config.n_basis))  # [N, N]
    psi_g = promp.basis(np.linspace(0.0, 1.0, grid), config)  # [G, N]
    a = np.vstack([psi_g, promp.basis(np.zeros(1), config)])  # [G + 1, N]: grid rows, then q(0)
    for m in (phi, hess, psi_g, a):
        m.setflags(write=False)
    return phi, hess, a


_QUIETED: set = set()


@contextmanager
def _quiet_stdout(key: tuple):
    """Silence file descriptor 1 around the first call of each qpOASES solver (its banner), and
    Python's ``sys.stdout`` too (CasADi forwards C output there, e.g. into a test's CliRunner)."""
    if key in _QUIETED:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null, redirect_stdout(io.StringIO()):
            os.dup2(null.fileno(), 1)
            yield
    finally:
        _flush_c_stdout()  # the banner sits in C's stdio buffer until flushed
        os.dup2(saved, 1)
        os.close(saved)
        _QUIETED.add(key)


def _flush_c_stdout() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@lru_cache(maxsize=16)
def _solver(n: int, rows: int):
    import casadi as ca

    opts = {"printLevel": "none", "error_on_fail": False}
    return ca.conic("joint_limits", "qpoases", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(rows, n)}, opts)


def solve_joint_qp(
    w0: np.ndarray, hess: np.ndarray, a: np.ndarray, lba: np.ndarray, uba: np.ndarray
) -> np.ndarray:
    """min 1/2 (w - w0)^T H (w - w0) s.t. lba <= A w <= uba, with CasADi conic + qpOASES.

    Parameters
    ----------
    w0 : array, shape (N,)
    hess : array, shape (N, N), positive definite
    a : array, shape (R, N)
    lba, uba : arrays, shape (R,)

    Returns
    -------
    w : array, shape (N,)

    Raises
    ------
    QPError
        When the solver does not report success (e.g. infeasible constraints).
    """
    with _quiet_stdout((len(w0), len(a))):  # qpOASES prints a licence banner on its first solve
        solver = _solver(len(w0), len(a))
        sol = solver(h=hess, g=-hess @ w0, a=a, lba=lba, uba=uba)
    stats = solver.stats()
    if not stats.get("success", False):
        raise QPError(f"qpOASES: {stats.get('return_status', 'failed')}")
    w = np.asarray(sol["x"]).ravel()
    if not np.all(np.isfinite(w)):
        raise QPError("qpOASES returned non-finite weights")
    return w


def project_weights(
    weights: np.ndarray,
    start_state: np.ndarray,
    config: ProMPConfig,
    lower: np.ndarray,
    upper: np.ndarray,
    margin: float,
    grid: int = 300,
) -> ProjectionResult:
    """Project joint-major weights onto the joint-limit band, keeping q(0) = ``start_state``.

    Parameters
    ----------
    weights : array, shape (7 * N,)
    start_state : array, shape (7,)
    lower, upper : arrays, shape (7,)
        Position limits, rad.
    margin : float
        rad, kept inside the limits on the grid.
    grid : int
        Initial grid size (doubled up to three times until the excursion bound < margin / 2).

    Raises
    ------
    QPError
        Infeasible or failed QP, or no grid fine enough.
    """
    n, nj = config.n_basis, config.n_joints
    w_in = np.asarray(weights, dtype=float).reshape(nj, n)
    l2 = curvature_constant(config)
    w = w_in.copy()
    for _ in range(MAX_GRID_DOUBLINGS + 1):
        phi, hess, a = _matrices(config, grid)
        dz = 1.0 / (grid - 1)
        vals = w_in @ a[:-1].T  # [7, G]
        lo, hi = lower + margin, upper - margin
        outside = (vals.min(axis=1) < lo) | (vals.max(axis=1) > hi)
        w = w_in.copy()
        projected = tuple(int(j) for j in np.flatnonzero(outside))
        for j in projected:
            lba = np.concatenate([np.full(grid, lo[j]), [start_state[j]]])
            uba = np.concatenate([np.full(grid, hi[j]), [start_state[j]]])
            w[j] = solve_joint_qp(w_in[j], hess, a, lba, uba)
        spread = np.abs(w - w.mean(axis=1, keepdims=True)).max(axis=1)
        excursion = dz**2 / 8.0 * l2 * spread  # [7]
        if np.all(excursion < 0.5 * margin):
            break
        grid = 2 * grid - 1
    else:
        raise QPError(
            f"no constraint grid up to {grid} points bounds the inter-grid excursion below half the "
            f"{margin} rad margin (largest bound {excursion.max():.3g} rad)"
        )
    vals = w @ a[:-1].T
    min_dist = np.minimum(vals.min(axis=1) - lower, upper - vals.max(axis=1)) - excursion
    corr = float(np.max(np.abs(phi @ (w - w_in).T))) if projected else 0.0
    return ProjectionResult(
        weights=w.ravel(),
        projected_joints=projected,
        max_correction=corr,
        grid=grid,
        excursion_bound=excursion,
        min_distance=min_dist,
    )


@dataclass(frozen=True)
class ProjectionStage:
    """Stage 2: the conditioned weights projected inside the joint limits; refuses a trajectory
    that leaves the margin band by more than ``max_projection_correction``, a failed QP, a larger
    correction, or a result not certified half the margin inside the limits at every instant."""

    name: ClassVar[str] = "projection"

    def run(self, draft: Draft) -> StageOutcome:
        config, lim, cfg = draft.config, draft.limits, draft.promp_config
        bound, margin = config.max_projection_correction, config.position_margin
        weights = draft.start.weights
        found = Findings()
        q_c = promp.weights_to_trajectory(weights, cfg)
        worst = float(np.max(np.maximum(lim.lower + margin - q_c, q_c - lim.upper + margin)))
        if worst > bound:
            found.add("limits.correction", worst, bound, False,
                      "rad; lower bound: the trajectory leaves the margin band by this much")
            found.refuse(JointLimitRefusal, f"trajectory leaves the joint limits by {worst:.3f} rad, more than the "
                                            f"{bound} rad a projection may correct")
            return found.outcome(None)
        try:
            proj = project_weights(weights, draft.start_state, cfg, lim.lower, lim.upper, margin,
                                   config.projection_grid)
        except QPError as exc:
            found.add("limits.qp", 0.0, 1.0, False, str(exc))
            found.refuse(JointLimitRefusal, f"joint-limit projection failed: {exc}")
            return found.outcome(None)
        joints = [j + 1 for j in proj.projected_joints]
        found.corrections["projection_joints"] = joints
        found.corrections["projection_max_change"] = proj.max_correction
        found.corrections["projection_grid"] = proj.grid
        ok = proj.max_correction <= bound
        certified = bool(proj.min_distance.min() >= 0.5 * margin - 1e-9)
        found.add("limits.correction", proj.max_correction, bound, ok,
                  f"max joint change by the QP over the trajectory, rad (joints {joints})")
        found.add("limits.min_distance", float(proj.min_distance.min()), 0.5 * margin, certified,
                  f"certified distance to a position limit at every instant (grid {proj.grid}, "
                  f"excursion bound {proj.excursion_bound.max():.2e} rad), rad")
        if not ok:
            found.refuse(JointLimitRefusal, f"joint-limit correction {proj.max_correction:.3f} rad exceeds the "
                                            f"{bound} rad bound")
        elif not certified:
            found.refuse(JointLimitRefusal, "projected trajectory is not certified inside the position limits")
        return found.outcome(proj)
