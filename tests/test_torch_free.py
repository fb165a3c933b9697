"""The edge runtime never needs torch: importing it, the public names and the CLI never even try.

Strict: a meta-path finder records every attempt to import ``torch`` (a guarded
``try: import torch`` included) while every module outside ``deepmp_edge.export`` is imported, the
public names are resolved and ``deepmp-edge --help`` runs; no attempt may be recorded, and no
import may fail.
"""

import subprocess
import sys
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"

CHECK = r"""
import importlib, pkgutil, sys

attempts = []

class Spy:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            attempts.append(name)
        return None

sys.meta_path.insert(0, Spy())

import deepmp_edge
for name in deepmp_edge.__all__:
    getattr(deepmp_edge, name)
names = []
for package in PACKAGES:  # [tool.setuptools].packages (safety/ and zoo/ live outside deepmp_edge/)
    if package == "deepmp_edge.export" or package.startswith("deepmp_edge.export."):
        continue
    names.append(package)
    pkg = importlib.import_module(package)
    names += [f"{package}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__) if not m.ispkg]
for name in names:
    importlib.import_module(name)  # any ImportError fails the test
assert {"deepmp_edge.safety.pipeline", "deepmp_edge.planning.planner", "deepmp_edge.cli",
        "deepmp_edge.sim.generate", "deepmp_edge.bench.latency", "deepmp_edge.io.zoo",
        "deepmp_edge.zoo"} <= set(names), names

import deepmp_edge.cli
sys.argv = ["deepmp-edge", "--help"]
try:
    deepmp_edge.cli.main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
assert not attempts, f"torch import attempted: {attempts}"
assert "torch" not in sys.modules, sorted(m for m in sys.modules if m.startswith("torch"))
print("TORCH-FREE", len(names))
"""


def test_runtime_and_cli_help_never_import_torch():
    packages = tomllib.loads(PYPROJECT.read_text())["tool"]["setuptools"]["packages"]
    check = CHECK.replace("PACKAGES", repr(packages))
    out = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "TORCH-FREE" in out.stdout
