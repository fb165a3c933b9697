"""The edge runtime never needs torch: imports and the CLI leave it out of sys.modules."""

import subprocess
import sys

CHECK = r"""
import sys, runpy
import deepmp_edge, deepmp_edge.promp, deepmp_edge.dmp, deepmp_edge.robot, deepmp_edge.camera
import deepmp_edge.preprocess, deepmp_edge.cli
import importlib
for name in ("safety", "deepmp_edge.data", "deepmp_edge.zoo", "deepmp_edge.planner"):
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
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
