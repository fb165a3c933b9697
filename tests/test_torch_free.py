"""The edge runtime never needs torch: imports and the CLI leave it out of sys.modules."""

import subprocess
import sys

CHECK = r"""
import sys, runpy
import deepmp_edge, deepmp_edge.core.promp, deepmp_edge.core.dmp, deepmp_edge.core.robot, deepmp_edge.core.camera
import deepmp_edge.core.preprocess, deepmp_edge.cli
import deepmp_edge.safety, deepmp_edge.sim, deepmp_edge.io.zoo, deepmp_edge.planning.planner
sys.argv = ["deepmp-edge", "--help"]
try:
    deepmp_edge.cli.main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))
print("TORCH-FREE")
"""


def test_runtime_and_cli_help_never_import_torch():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "TORCH-FREE" in out.stdout
