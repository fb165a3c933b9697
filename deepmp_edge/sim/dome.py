"""A synthetic dome phantom (mesh and height) and reach trajectories onto it: the safety tests' and the
safety benchmark's scene, built from the core alone."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.core.geometry import min_jerk_motion
from deepmp_edge.core.robot import HOME, inverse_kinematics

DOME_CENTRE = np.array([0.5, -0.08])
DOME_RADIUS = 0.07
DOME_HEIGHT = 0.05


def dome_mesh(centre=DOME_CENTRE, radius=DOME_RADIUS, height=DOME_HEIGHT, rings=24, segments=48):
    """Paraboloid dome z = H (1 - r^2 / R^2) on the table: vertices (V, 3), faces (F, 3)."""
    r = np.linspace(0.0, radius, rings + 1)[1:]
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    rr, aa = np.meshgrid(r, a, indexing="ij")
    ring = np.column_stack([centre[0] + rr.ravel() * np.cos(aa.ravel()), centre[1] + rr.ravel() * np.sin(aa.ravel()),
                            height * (1 - (rr.ravel() / radius) ** 2)])
    v = np.vstack([[centre[0], centre[1], height], ring])

    def idx(i, j):
        return 1 + i * segments + (j % segments)

    f = [[0, idx(0, j), idx(0, j + 1)] for j in range(segments)]
    for i in range(rings - 1):
        for j in range(segments):
            f += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    return v, np.array(f)


def dome_height(xy: np.ndarray) -> np.ndarray:
    r2 = ((np.asarray(xy) - DOME_CENTRE) ** 2).sum(axis=-1) / DOME_RADIUS**2
    return np.where(r2 < 1, DOME_HEIGHT * (1 - r2), 0.0)


@lru_cache(maxsize=8)
def contact_pose(press: float = 0.002, dx: float = 0.0) -> np.ndarray:
    """Joint state pressing ``press`` along the normal into the dome at centre + (dx, 0), the
    approach axis along the inward normal."""
    xy = DOME_CENTRE + np.array([dx, 0.0])
    grad = -2 * DOME_HEIGHT * (xy - DOME_CENTRE) / DOME_RADIUS**2
    normal = np.array([-grad[0], -grad[1], 1.0]) / np.linalg.norm([grad[0], grad[1], 1.0])
    target = np.array([xy[0], xy[1], float(dome_height(xy))]) - press * normal
    return inverse_kinematics(target, axis=-normal, q0=HOME)


def reach(q_goal: np.ndarray, n: int = 150, start: np.ndarray = HOME) -> np.ndarray:
    """Joint-space minimum-jerk reach start -> goal, shape (n, 7)."""
    return min_jerk_motion(start, q_goal, n)
