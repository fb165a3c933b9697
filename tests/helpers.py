"""What several test modules share, importable from any folder under ``tests/``.

``tests/conftest.py`` puts this folder on ``sys.path`` (pytest's default ``prepend`` import mode
inserts a conftest's folder), so a test anywhere below it writes ``from helpers import ROOT``.
Fixtures built from these live in ``tests/conftest.py``.
"""

from __future__ import annotations

from pathlib import Path

from deepmp_edge.safety.scene import Scene
from deepmp_edge.sim.dome import dome_mesh

#: The repository's root (``pyproject.toml``, ``README.md``, ``docs/``), wherever a test file sits.
ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def dome_scene() -> Scene:
    """The synthetic dome (:mod:`deepmp_edge.sim.dome`) on the table at z = 0, base frame."""
    v, f = dome_mesh()
    return Scene(0.0, v, f)
