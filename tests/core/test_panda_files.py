"""core/robot.panda_files finds example-robot-data as importlib.metadata does, without importing it."""

import importlib.metadata
import subprocess
import sys
from pathlib import Path

from deepmp_edge.core import robot


def test_the_share_folder_is_the_distributions():
    dist = importlib.metadata.distribution("example-robot-data")
    assert robot.panda_files()[2] == Path(str(dist.locate_file("cmeel.prefix/share")))
    assert robot._distribution_site("Example_Robot.Data") == robot._distribution_site("example-robot-data")
    assert robot._distribution_site("no-such-distribution-here") is None


def test_an_egg_info_found_first_falls_back(tmp_path, monkeypatch):
    (tmp_path / "example_robot_data-0.1.egg-info").mkdir()
    monkeypatch.setattr(sys, "path", [str(tmp_path), *sys.path])
    assert robot._distribution_site("example-robot-data") is None


def test_loading_the_panda_leaves_importlib_metadata_unimported():
    """importlib.metadata imports email: 30-50 ms of a cold plan."""
    code = ("import sys\n"
            "from deepmp_edge.core.robot import HOME, forward_kinematics\n"
            "forward_kinematics(HOME)\n"
            "print('importlib.metadata' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
