"""Probabilistic Movement Primitives for the 7-joint Panda (numpy only, no I/O).

The joint trajectory is a weighted sum of normalised Gaussian basis functions of the phase
z in [0, 1] (paper eq. 1-4):

.. math::

    q_j(z) = \\sum_i \\theta_{j,i} \\psi_i(z), \\qquad
    \\psi_i(z) = \\frac{b_i(z)}{\\sum_k b_k(z)}, \\qquad
    b_i(z) = \\exp\\left(-\\frac{(z - c_i)^2}{2h}\\right)

with centres :math:`c_i = (i-1)/(N-1)` and width h (a variance). Weights are joint-major: the N
weights of joint 1, then joint 2, ... so a weight vector has shape ``(7 * N,)`` and a batch
``(B, 7 * N)``; trajectories are ``(B, T, 7)``.

Conventions follow ``docs/facts.md`` section 1 (Paraschos et al. 2013; Sanni et al.
2022, deep movement primitives). The weight space itself, :class:`ProMPConfig`, is defined in
:mod:`deepmp_edge.core.promp_config` and used from here as ``promp.ProMPConfig``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from deepmp_edge.core.promp_config import ProMPConfig  # the weight space, part of this module's surface
from deepmp_edge.core.validate import as_array

__all__ = [
    "ProMPConfig",
    "ProMPDistribution",
    "basis",
    "basis_derivatives",
    "basis_on_grid",
    "basis_matrix",
    "observation_matrix",
    "weights_to_trajectory",
    "trajectory_derivatives",
    "trajectory_to_weights",
    "fit_weights",
    "fit_distribution",
    "marginal",
    "condition",
    "condition_mean",
    "sample",
    "phase",
]


def phase(n_samples: int) -> np.ndarray:
    """Phase grid of a trajectory with ``n_samples`` samples, shape (n_samples,), 0 to 1."""
    return np.linspace(0.0, 1.0, int(n_samples))


def basis(z: np.ndarray, config: ProMPConfig, order: int = 0) -> np.ndarray:
    """Normalised basis or its ``order``-th derivative with respect to phase.

    Parameters
    ----------
    z : array, shape (T,)
        Phase values (normally in [0, 1]).
    config : ProMPConfig
    order : int
        0 for psi, 1..3 for d^k psi / dz^k (velocity, acceleration, jerk in phase units).

    Returns
    -------
    Psi : array, shape (T, N)
        Rows of ``order = 0`` sum to one.
    """
    if order not in (0, 1, 2, 3):
        raise ValueError(f"order: expected 0, 1, 2 or 3, got {order}")
    return basis_derivatives(z, config, order)[order]


def basis_derivatives(z: np.ndarray, config: ProMPConfig, max_order: int = 2) -> tuple[np.ndarray, ...]:
    """The basis and its derivatives up to ``max_order`` in one pass: a tuple of (T, N) arrays
    ``(psi, psi', ...)`` (what :func:`basis` returns for each order, at the cost of one call)."""
    if max_order not in (0, 1, 2, 3):
        raise ValueError(f"max_order: expected 0, 1, 2 or 3, got {max_order}")
    z = as_array("z", z, ndim=1)
    return _basis_derivatives(z, config, max_order)


def _basis_derivatives(z: np.ndarray, config: ProMPConfig, order: int) -> tuple[np.ndarray, ...]:
    """:func:`basis_derivatives` of a validated z (T,): the same operations in the same order,
    written into as few (T, N) buffers as they need (the same values to the bit; fewer
    temporaries for the 1 kHz evaluations of stage 5, tens of thousands of phases)."""
    h = config.width
    d = z[:, None] - config.centres[None, :]  # [T, N]
    # Subtracting the per-row maximum exponent keeps exp() finite for narrow bases; it cancels
    # in every normalised quantity below.
    e = np.square(d)  # e = -(d**2) / (2 h)
    np.negative(e, out=e)
    e /= 2.0 * h
    e -= e.max(axis=1, keepdims=True)
    b0 = np.exp(e, out=e)
    # derivatives of b with respect to z
    dh = d / h
    b = [b0]
    if order >= 1:
        b1 = np.negative(dh)  # -dh * b0
        b1 *= b0
        b.append(b1)
    if order >= 2:
        b2 = np.square(dh)  # (dh**2 - 1 / h) * b0
        b2 -= 1.0 / h
        b2 *= b0
        b.append(b2)
    if order >= 3:
        b.append((-(dh**3) + 3.0 * d / h**2) * b0)
    s = [bk.sum(axis=1, keepdims=True) for bk in b]  # S and its derivatives
    psi = [b0 / s[0]]
    if order >= 1:  # (b1 - psi0 S') / S, in b1's buffer
        b1 -= psi[0] * s[1]
        b1 /= s[0]
        psi.append(b1)
    if order >= 2:  # (b2 - 2 psi1 S' - psi0 S'') / S, in b2's buffer
        t = 2 * psi[1]
        t *= s[1]
        b2 -= t
        np.multiply(psi[0], s[2], out=t)
        b2 -= t
        b2 /= s[0]
        psi.append(b2)
    if order >= 3:
        psi.append((b[3] - 3 * psi[2] * s[1] - 3 * psi[1] * s[2] - psi[0] * s[3]) / s[0])
    return tuple(psi)


#: Phases per block of :func:`trajectory_derivatives`: the basis of a block stays in cache.
DERIVATIVE_BLOCK = 1024


@lru_cache(maxsize=64)
def _grid_basis(config: ProMPConfig, n_samples: int, order: int) -> np.ndarray:
    out = basis(phase(n_samples), config, order)
    out.setflags(write=False)
    return out


def basis_on_grid(config: ProMPConfig, n_samples: int, order: int = 0) -> np.ndarray:
    """Psi on the uniform grid of ``n_samples`` phases, shape (T, N): computed once per
    (config, grid size, order) and shared (a read-only array; copy it to modify)."""
    if order not in (0, 1, 2, 3):
        raise ValueError(f"order: expected 0, 1, 2 or 3, got {order}")
    if int(n_samples) < 1:
        raise ValueError(f"n_samples: expected >= 1, got {n_samples}")
    return _grid_basis(config, int(n_samples), int(order))


def basis_matrix(config: ProMPConfig, n_samples: int | None = None, order: int = 0) -> np.ndarray:
    """Phi on the config's uniform phase grid: shape (T, N) with T = ``n_samples`` or config's
    (cached, read-only: see :func:`basis_on_grid`)."""
    return basis_on_grid(config, config.n_samples if n_samples is None else n_samples, order)


def observation_matrix(z: np.ndarray, config: ProMPConfig, order: int = 0) -> np.ndarray:
    """Block matrix H mapping a joint-major weight vector to joint values at phases ``z``.

    Returns
    -------
    H : array, shape (T * 7, 7 * N)
        Row ``t * 7 + j`` gives joint j at phase ``z[t]``: ``q.ravel() = H @ w`` for q (T, 7).
    """
    psi = basis(z, config, order)  # [T, N]
    eye = np.eye(config.n_joints)
    # [T, 7, 7, N] -> [T*7, 7*N]: H[t, j, k, n] = delta_jk psi[t, n]
    return np.einsum("tn,jk->tjkn", psi, eye).reshape(len(psi) * config.n_joints, config.n_weights)


def _weights_blocks(weights: np.ndarray, config: ProMPConfig) -> tuple[np.ndarray, bool]:
    w = as_array("weights", weights, ndim=(1, 2))
    single = w.ndim == 1
    w2 = w[None] if single else w
    if w2.shape[1] != config.n_weights:
        raise ValueError(
            f"weights: expected {config.n_weights} = {config.n_joints} joints x {config.n_basis} "
            f"basis per sample, got {w2.shape[1]}"
        )
    return w2.reshape(len(w2), config.n_joints, config.n_basis), single


def weights_to_trajectory(
    weights: np.ndarray, config: ProMPConfig, z: np.ndarray | None = None, order: int = 0
) -> np.ndarray:
    """Trajectories (or phase derivatives of order ``order``) from joint-major weights.

    Parameters
    ----------
    weights : array, shape (B, 7 * N) or (7 * N,)
    z : array, shape (T,), optional
        Phases; the config's uniform grid of T samples by default.

    Returns
    -------
    q : array, shape (B, T, 7) or (T, 7) for a single weight vector
    """
    w, single = _weights_blocks(weights, config)  # [B, 7, N]
    psi = basis_on_grid(config, config.n_samples, order) if z is None else basis(z, config, order)  # [T, N]
    q = np.einsum("tn,bjn->btj", psi, w)  # [B, T, 7]
    return q[0] if single else q


def trajectory_derivatives(weights: np.ndarray, config: ProMPConfig, z: np.ndarray, max_order: int = 2) -> tuple[np.ndarray, ...]:
    """q(z) and its phase derivatives up to ``max_order`` from one basis evaluation.

    Parameters
    ----------
    weights : array, shape (7 * N,)
    z : array, shape (T,)

    Returns
    -------
    tuple of arrays, each shape (T, 7): ``(q, dq/dz, ...)``
    """
    w, single = _weights_blocks(weights, config)
    if not single:
        raise ValueError(f"weights: expected one weight vector ({config.n_weights},), got {np.shape(weights)}")
    if max_order not in (0, 1, 2, 3):
        raise ValueError(f"max_order: expected 0, 1, 2 or 3, got {max_order}")
    z = as_array("z", z, ndim=1)
    wt = w[0].T  # [N, 7]
    if len(z) <= DERIVATIVE_BLOCK:
        return tuple(psi @ wt for psi in _basis_derivatives(z, config, max_order))
    # the basis in blocks of phases (every row depends on its own phase only: the same values),
    # the products with the weights in one call each, as before (a BLAS product of a few rows
    # may sum in another order)
    psi = tuple(np.empty((len(z), config.n_basis)) for _ in range(max_order + 1))
    for i in range(0, len(z), DERIVATIVE_BLOCK):
        for o, block in zip(psi, _basis_derivatives(z[i:i + DERIVATIVE_BLOCK], config, max_order)):
            o[i:i + DERIVATIVE_BLOCK] = block
    return tuple(p @ wt for p in psi)


def _ridge_projector(psi: np.ndarray, ridge: float) -> np.ndarray:
    """(lambda I + Psi^T Psi)^-1 Psi^T, shape (N, T)."""
    n = psi.shape[1]
    return np.linalg.solve(ridge * np.eye(n) + psi.T @ psi, psi.T)


@lru_cache(maxsize=32)
def _grid_projector(config: ProMPConfig, n_samples: int) -> np.ndarray:
    """The ridge projector of the uniform grid of ``n_samples`` phases (cached, read-only)."""
    out = _ridge_projector(basis_on_grid(config, n_samples), config.ridge)
    out.setflags(write=False)
    return out


def trajectory_to_weights(trajectory: np.ndarray, config: ProMPConfig) -> np.ndarray:
    """Ridge fit of trajectories that share one length (paper eq. 9), batched.

    Parameters
    ----------
    trajectory : array, shape (B, T, 7) or (T, 7)
        Each sample mapped to phase [0, 1] over its T samples.

    Returns
    -------
    weights : array, shape (B, 7 * N) or (7 * N,)
    """
    q = as_array("trajectory", trajectory, ndim=(2, 3))
    single = q.ndim == 2
    q3 = q[None] if single else q
    if q3.shape[2] != config.n_joints:
        raise ValueError(f"trajectory: expected {config.n_joints} joint columns, got {q3.shape[2]}")
    if q3.shape[1] < 2:
        raise ValueError(f"trajectory: expected at least 2 samples, got {q3.shape[1]}")
    proj = _grid_projector(config, q3.shape[1])  # [N, T]
    w = np.einsum("nt,btj->bjn", proj, q3).reshape(len(q3), config.n_weights)
    return w[0] if single else w


def fit_weights(demos: Sequence[np.ndarray], config: ProMPConfig) -> np.ndarray:
    """Ridge-fit demonstrations of any lengths, each on its own phase grid.

    Demonstrations of equal length are solved together (one batched solve per distinct length).

    Parameters
    ----------
    demos : sequence of arrays, each shape (T_i, 7)

    Returns
    -------
    weights : array, shape (len(demos), 7 * N)
    """
    if len(demos) == 0:
        raise ValueError("demos: expected at least one demonstration, got none")
    arrays = [as_array(f"demos[{i}]", d, shape=(None, config.n_joints)) for i, d in enumerate(demos)]
    out = np.empty((len(arrays), config.n_weights))
    lengths = np.array([len(a) for a in arrays])
    for length in np.unique(lengths):
        idx = np.flatnonzero(lengths == length)
        out[idx] = trajectory_to_weights(np.stack([arrays[i] for i in idx]), config).reshape(len(idx), -1)
    return out


@dataclass(frozen=True)
class ProMPDistribution:
    """Gaussian over joint-major weights, p(theta) = N(mean, cov), plus observation noise.

    Attributes
    ----------
    mean : array, shape (7 * N,)
    cov : array, shape (7 * N, 7 * N)
    config : ProMPConfig
    noise : float
        Variance of the observation noise epsilon_q added to the marginal, rad^2.
    """

    mean: np.ndarray
    cov: np.ndarray
    config: ProMPConfig
    noise: float = 0.0


def fit_distribution(
    weights: np.ndarray, config: ProMPConfig, regulariser: float = 1e-8, noise: float = 0.0
) -> ProMPDistribution:
    """Maximum-likelihood Gaussian over weights from many demonstrations.

    Parameters
    ----------
    weights : array, shape (B, 7 * N), B >= 2
    regulariser : float
        Added to the covariance diagonal so it stays positive definite.
    """
    w = as_array("weights", weights, shape=(None, config.n_weights))
    if len(w) < 2:
        raise ValueError(f"weights: need at least 2 samples to fit a covariance, got {len(w)}")
    mean = w.mean(axis=0)
    cov = np.cov(w, rowvar=False) + regulariser * np.eye(config.n_weights)
    return ProMPDistribution(mean=mean, cov=cov, config=config, noise=noise)


def marginal(dist: ProMPDistribution, z: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """p(q_t | rho) = N(Psi_t mu, Psi_t Sigma Psi_t^T + Sigma_q) at every phase.

    Returns
    -------
    mean : array, shape (T, 7)
    cov : array, shape (T, 7, 7)
    """
    cfg = dist.config
    zz = phase(cfg.n_samples) if z is None else as_array("z", z, ndim=1)
    h = observation_matrix(zz, cfg).reshape(len(zz), cfg.n_joints, cfg.n_weights)  # [T, 7, 7N]
    mean = h @ dist.mean  # [T, 7]
    cov = np.einsum("tjw,wv,tkv->tjk", h, dist.cov, h) + dist.noise * np.eye(cfg.n_joints)
    return mean, cov


def condition(
    dist: ProMPDistribution,
    z: np.ndarray | float,
    q: np.ndarray,
    obs_var: float | np.ndarray = 1e-10,
) -> ProMPDistribution:
    """Condition on via-points q(z_v) = q_v (Gaussian conditioning, Paraschos et al. 2013).

    Parameters
    ----------
    z : float or array, shape (V,)
        Phases of the via-points (0 for the start, 1 for the goal).
    q : array, shape (7,) or (V, 7)
        Joint values at those phases.
    obs_var : float or array, shape (V * 7,) or (V * 7, V * 7)
        Variance of each via-point observation (near 0 for a hard constraint).

    Returns
    -------
    ProMPDistribution conditioned on the via-points.
    """
    h, gain, mean = _conditioned(dist, z, q, obs_var)
    cov = dist.cov - gain @ h @ dist.cov
    cov = 0.5 * (cov + cov.T)
    return ProMPDistribution(mean=mean, cov=cov, config=dist.config, noise=dist.noise)


def condition_mean(dist: ProMPDistribution, z: np.ndarray | float, q: np.ndarray,
                   obs_var: float | np.ndarray = 1e-10) -> np.ndarray:
    """``condition(dist, z, q, obs_var).mean``, shape (7 * N,), the same values, without the
    conditioned covariance (two (7N x 7N) products a caller that keeps only the mean discards)."""
    return _conditioned(dist, z, q, obs_var)[2]


def _conditioned(dist: ProMPDistribution, z, q, obs_var) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H (V*7, 7N), the gain (7N, V*7) and the conditioned mean (7N,) of :func:`condition`."""
    cfg = dist.config
    zz = np.atleast_1d(as_array("z", z, ndim=(0, 1)))
    qq = as_array("q", q, ndim=(1, 2))
    if qq.size != len(zz) * cfg.n_joints:
        raise ValueError(f"q: expected shape ({len(zz)}, {cfg.n_joints}), got {qq.shape}")
    qq = qq.reshape(len(zz), cfg.n_joints)
    h = observation_matrix(zz, cfg)  # [V*7, 7N]
    r = np.asarray(obs_var, dtype=float)
    r = np.diag(np.broadcast_to(r, (h.shape[0],))) if r.ndim <= 1 else r
    hc = h @ dist.cov  # [V*7, 7N], once: S and the gain read the same product
    s = hc @ h.T + r  # [V*7, V*7] (h @ cov @ h.T evaluates left to right: the same values)
    gain = np.linalg.solve(s, hc).T  # [7N, V*7] = Sigma H^T S^-1 (S symmetric)
    return h, gain, dist.mean + gain @ (qq.ravel() - h @ dist.mean)


def sample(dist: ProMPDistribution, n: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``n`` weight vectors, shape (n, 7 * N)."""
    # eigh tolerates the tiny negative eigenvalues a hard conditioning leaves behind
    vals, vecs = np.linalg.eigh(dist.cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    return dist.mean + rng.standard_normal((int(n), len(dist.mean))) @ root.T
