"""toppra is imported without matplotlib (safety.retime._toppra), and matplotlib is untouched after."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()


def test_toppra_loads_without_matplotlib_and_a_later_import_is_the_real_one():
    out = _run(
        "import sys\n"
        "from deepmp_edge.safety.retime import _toppra\n"
        "algo, constraint, path = _toppra()\n"
        "print('matplotlib' in sys.modules, hasattr(algo, 'TOPPRA'))\n"
        "import matplotlib.pyplot as plt\n"
        "print(callable(plt.figure))\n")
    assert out.splitlines() == ["False True", "True"]


def test_an_already_loaded_matplotlib_is_left_as_it_is():
    out = _run(
        "import matplotlib, sys\n"
        "from deepmp_edge.safety.retime import _toppra\n"
        "_toppra()\n"
        "import matplotlib.pyplot as plt\n"
        "print(sys.modules['matplotlib'] is matplotlib, callable(plt.figure))\n")
    assert out == "True True"
