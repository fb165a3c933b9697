"""What a cold ``deepmp-edge plan`` loads (issue 12: the cold start): the command line's start-up
leaves the simulator, matplotlib, torch, html, importlib.metadata and numpy.ma out; the Lab tables
OpenCV builds on its first conversion are built off the main thread, and the conversion gives
OpenCV's own values."""

import subprocess
import sys

import numpy as np


def test_cli_start_up_leaves_heavy_modules_out():
    # run several times: a process that exits while the Lab-table thread is inside OpenCV must not abort
    code = ("import deepmp_edge.cli, sys; "
            "print(sorted(m for m in ("
            "'deepmp_edge.sim', 'matplotlib', 'torch', 'deepmp_edge.demo', 'deepmp_edge.rehearsal', "
            "'html', 'importlib.metadata', 'numpy.ma') if m in sys.modules))")
    for _ in range(3):
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        assert run.stdout.strip() == "[]"
        assert "terminate" not in run.stderr


def test_body_contrast_waits_for_the_lab_tables_and_matches_opencv():
    import cv2

    from deepmp_edge.planning import consistency

    rng = np.random.default_rng(3)
    rgb = np.clip(rng.normal((40, 60, 200), 8, size=(60, 80, 3)), 0, 255).astype(np.uint8)  # a blue table
    rgb[15:45, 25:55] = np.clip(rng.normal((200, 120, 110), 8, size=(30, 30, 3)), 0, 255)  # a skin-coloured dome
    mask = np.zeros((60, 80), bool)
    mask[15:45, 25:55] = True
    outside, inside = consistency._outline_distances(mask)
    got = consistency._body_contrast(rgb, outside, inside)
    assert not consistency._LAB_TABLES.is_alive()
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    a, b = lab[inside > 6], lab[(outside > 5) & (outside <= 20)]
    pooled = np.sqrt((a.var(axis=0) + b.var(axis=0)) / 2) + 1.0
    assert got == float(np.linalg.norm((a.mean(axis=0) - b.mean(axis=0)) / pooled))
    assert got > 3.0  # the dome's colour differs from the table's


def test_a_fork_right_after_the_import_gets_the_lab_tables_built():
    """A child forked while the thread may still build the tables converts to Lab like the parent."""
    code = ("import os, numpy as np\n"
            "import deepmp_edge.planning.consistency as c\n"
            "import cv2\n"
            "pid = os.fork()\n"
            "img = np.arange(300, dtype=np.uint8).reshape(10, 10, 3)\n"
            "lab = cv2.cvtColor(img, cv2.COLOR_RGB2LAB)\n"
            "if pid == 0:\n"
            "    os._exit(0 if int(lab.sum()) == LAB_SUM else 3)\n"
            "_, status = os.waitpid(pid, 0)\n"
            "print(os.waitstatus_to_exitcode(status), c._LAB_TABLES.is_alive())\n")
    import cv2

    want = int(cv2.cvtColor(np.arange(300, dtype=np.uint8).reshape(10, 10, 3), cv2.COLOR_RGB2LAB).sum())
    run = subprocess.run([sys.executable, "-c", code.replace("LAB_SUM", str(want))], capture_output=True, text=True,
                         timeout=60, check=True)
    assert run.stdout.split() == ["0", "False"]
