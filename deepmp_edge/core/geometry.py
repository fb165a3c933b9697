"""Shared curve geometry: the minimum-jerk time law and straight joint-space motions along it.

One home for what the simulator's demonstrations, the dome test scene, the classical baselines and
the examination's return moves all use.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.validate import as_array

__all__ = ["min_jerk", "min_jerk_motion"]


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
