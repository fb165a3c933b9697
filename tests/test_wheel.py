"""The built wheel is the whole product: installed in a clean venv, away from the source tree, it plans.

The wheel is built (``pip wheel --no-deps``) from a copy of the files git tracks or would track,
so the shared working tree gets no ``build/`` folder. It is installed with ``--no-deps`` into a
fresh venv whose only link to this checkout is a ``.pth`` file naming the development venv's
import paths for the third-party dependencies (they hold no copy of deepmp_edge: the editable
install there is a finder that a plain ``.pth`` path line does not activate). The plan runs in
an empty working directory with no ``DEEPMP_EDGE_*`` variables, so the zoo, the safety defaults
and the robot model must all come from the installed package (``importlib.resources``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

PLAN = r"""
import json, sys
from pathlib import Path

root = Path(sys.argv[1]).resolve()
venv = Path(sys.prefix).resolve()
assert not any(Path(p or ".").resolve() in (root, root / "deepmp_edge") for p in sys.path), sys.path

from deepmp_edge import Planner, Refusal
import deepmp_edge
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.io.zoo import ZOO_DIR
from deepmp_edge.safety.config import DEFAULTS_PATH

for name, where in (("package", deepmp_edge.__file__), ("zoo", ZOO_DIR)):
    assert Path(where).resolve().is_relative_to(venv), (name, where, venv)
assert Path(DEFAULTS_PATH).is_file() and Path(DEFAULTS_PATH).resolve().is_relative_to(venv), DEFAULTS_PATH

planner = Planner(model="cnn_residual", threads=1)
image, depth = read_image("frame.png", planner.intrinsics("rtp")), read_depth("frame.npy", planner.intrinsics("rtp"))
plan = planner.plan(image, depth, task="rtp")
print(json.dumps({"contact_end": [float(v) for v in plan.contact_end], "passed": bool(plan.safe.report.passed),
                  "samples": int(len(plan.safe.t))}))
"""

WANTED = [
    "deepmp_edge/__init__.py",
    "deepmp_edge/py.typed",
    "deepmp_edge/safety/defaults.json",
    "deepmp_edge/safety/pipeline.py",
    "deepmp_edge/export/__init__.py",
    "deepmp_edge/zoo/manifest.json",
]


def _source_copy(dest: Path) -> Path:
    """The files git tracks or would track (not ignored), as they are in the working tree."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, names):
        src = ROOT / name
        if src.is_file() and not name.startswith("tests/"):
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    src = _source_copy(work / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(work / "dist"), str(src)], check=True, capture_output=True, timeout=120)
    (whl,) = (work / "dist").glob("deepmp_edge-*.whl")
    return whl


def test_wheel_ships_one_namespace_with_the_zoo_and_the_defaults(wheel):
    import json

    import deepmp_edge

    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [n for n in WANTED if n not in names]
    assert not missing, missing
    # no generic top-level package (``safety`` is a popular PyPI name, ``export`` and ``zoo`` too)
    assert {n.split("/")[0] for n in names} == {"deepmp_edge", f"deepmp_edge-{deepmp_edge.__version__}.dist-info"}
    manifest = json.loads((ROOT / "zoo" / "manifest.json").read_text())
    cards = manifest["models"].values()
    for kind, files in (("model", {c["file"] for c in cards}), ("golden", {c["golden"]["file"] for c in cards})):
        absent = sorted(f for f in files if f"deepmp_edge/zoo/{f}" not in names)
        assert not absent, (kind, absent)
    assert len(manifest["models"]) >= 8


@pytest.mark.slow
def test_installed_wheel_plans_a_scene_without_the_source_tree(wheel, tmp_path):
    import json

    import cv2

    from deepmp_edge.planning.planner import Planner
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import render_scene

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True, timeout=120)
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # the development venv's import paths (site-packages and what its .pth files add, e.g. the
    # cmeel prefix of pinocchio), for the third-party dependencies only
    dev = Path(sys.prefix).resolve()
    deps = [p for p in sys.path if p and Path(p).resolve().is_relative_to(dev) and Path(p).is_dir()]
    assert sysconfig.get_paths()["purelib"] in deps, deps
    (site / "_deepmp_edge_deps.pth").write_text("".join(f"{p}\n" for p in deps))

    run = tmp_path / "run"
    run.mkdir()
    phantom = Phantom(0.43, -0.03, 0.4)
    rgb, depth = render_scene(phantom, np.random.default_rng(5))
    cv2.imwrite(str(run / "frame.png"), rgb[:, :, ::-1])
    np.save(run / "frame.npy", depth)

    env = {k: v for k, v in os.environ.items() if not k.startswith(("DEEPMP_EDGE", "PYTHON"))}
    out = subprocess.run([str(py), "-I", "-c", PLAN, str(ROOT)], cwd=run, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    cli = subprocess.run([str(env_dir / "bin" / "deepmp-edge"), "--help"], cwd=run, env=env,
                         capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0 and "plan" in cli.stdout, cli.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["passed"] and result["samples"] > 100, result
    # the installed package plans exactly what the source tree plans from the same files
    here = Planner(model="cnn_residual", threads=1)
    from deepmp_edge.io.inputs import read_depth, read_image

    intr = here.intrinsics("rtp")
    plan = here.plan(read_image(run / "frame.png", intr), read_depth(run / "frame.npy", intr), task="rtp")
    np.testing.assert_allclose(result["contact_end"], plan.contact_end, atol=1e-6)
    assert result["samples"] == len(plan.safe.t)
