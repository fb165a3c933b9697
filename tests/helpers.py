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
