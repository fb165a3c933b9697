"""Shared geometry: the minimum-jerk time law, straight joint-space motions along it, and the
smallest rotation between two directions.

One home for what the simulator's demonstrations, the dome test scene, the classical baselines,
the examination's return moves, the finger's contact frames and the camera levelling all use.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.validate import as_array

__all__ = ["min_jerk", "min_jerk_motion", "rotation_between"]


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile ``10 t^3 - 15 t^4 + 6 t^5`` of a phase ``tau`` (clipped to [0, 1]).

    Zero velocity and acceleration at both ends; same shape as ``tau``; 0 at 0 and 1 at 1.
    """
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return t**3 * (10.0 - 15.0 * t + 6.0 * t**2)


def min_jerk_motion(q_start: np.ndarray, q_goal: np.ndarray, n_samples: int = 150) -> np.ndarray:
    """Straight joint-space motion from ``q_start`` to ``q_goal`` on the minimum-jerk time law.

    Parameters
    ----------
    q_start, q_goal : array, shape (D,)
    n_samples : int, samples at phases 0, 1 / (n - 1), ..., 1 (both ends included)

    Returns
    -------
    trajectory : array, shape (n_samples, D), ``q_start`` first and ``q_goal`` last
    """
    q0 = as_array("q_start", q_start, ndim=1)
    q1 = as_array("q_goal", q_goal, shape=q0.shape)
    s = min_jerk(np.linspace(0.0, 1.0, int(n_samples)))  # [T]
    return q0[None, :] + s[:, None] * (q1 - q0)[None, :]


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` (3,) onto unit vector ``b`` (3,)
    (Rodrigues; the identity when they are parallel)."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.clip(np.dot(a, b), -1.0, 1.0))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx
