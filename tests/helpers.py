"""What several test modules share, importable from any folder under ``tests/``.

``tests/conftest.py`` puts this folder on ``sys.path`` (pytest's default ``prepend`` import mode
inserts a conftest's folder), so a test anywhere below it writes ``from helpers import ROOT``.
Fixtures built from these live in ``tests/conftest.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.safety.scene import Scene
from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach

#: The repository's root (``pyproject.toml``, ``README.md``, ``docs/``), wherever a test file sits.
ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def dome_scene() -> Scene:
    """The synthetic dome (:mod:`deepmp_edge.sim.dome`) on the table at z = 0, base frame."""
    v, f = dome_mesh()
    return Scene(0.0, v, f)


def reach_weights(depth: float = 0.002) -> np.ndarray:
    """RTP ProMP weights (7 N,) of the dome reach ending ``depth`` m into the skin at its apex."""
    return promp.trajectory_to_weights(reach(contact_pose(depth)), promp.ProMPConfig.for_task("rtp"))



def grid_scene(height, centre: np.ndarray, half_width: float, spacing: float = 0.001) -> Scene:
    """An analytic skin ``height`` (a function of plan-view points (..., 2) -> (...), metres)
    meshed on a square grid of ``spacing`` within ``half_width`` of ``centre`` (2,); the table at
    z = 0. The scene's own raster is 3 mm."""
    g = np.arange(-half_width, half_width + 1e-9, spacing)
    gx, gy = np.meshgrid(centre[0] + g, centre[1] + g, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    v = np.column_stack([xy, height(xy)])
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    f = np.vstack([np.column_stack([a, a + n, a + n + 1]), np.column_stack([a, a + n + 1, a + 1])])
    return Scene(0.0, v, f)


def tilted_frame(tilt: float, towards: float) -> np.ndarray:
    """A contact frame (3, 3) whose z axis points into the skin, tilted ``tilt`` rad away from
    vertical with its tip leaning towards plan-view angle ``towards``."""
    z = np.array([np.sin(tilt) * np.cos(towards), np.sin(tilt) * np.sin(towards), -np.cos(tilt)])
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def patch_deepest(point: np.ndarray, rot: np.ndarray, height, n: int = 21) -> float:
    """Brute force: how far the tactile patch's box with its contact frame at ``point`` (3,),
    ``rot`` (3, 3) reaches into the analytic skin ``height`` (see :func:`grid_scene`) along its
    axis (the largest move back that still leaves a box point below the skin), metres."""
    from deepmp_edge.planning.patch import patch_box

    lo, hi = patch_box()
    u = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    local = np.stack(np.meshgrid(*u, indexing="ij"), axis=-1).reshape(-1, 3)
    world = point + local @ rot.T
    deepest = 0.0
    for m in np.arange(0.0, 0.02, 0.0001):
        p = world - m * rot[:, 2]
        if np.any(height(p[:, :2]) > p[:, 2]):
            deepest = m
    return deepest
