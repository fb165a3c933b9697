"""What a cold ``deepmp-edge plan`` loads (issue 12: the cold start): the command line's start-up
leaves the exam, the simulator, matplotlib and torch out; the Lab tables OpenCV builds on its
first conversion are built off the main thread, and the conversion gives OpenCV's own values."""

import subprocess
import sys

import numpy as np


def test_cli_start_up_leaves_heavy_modules_out():
    # run several times: a process that exits while the Lab-table thread is inside OpenCV must not abort
    code = ("import deepmp_edge.cli, sys; "
            "print(sorted(m for m in ('deepmp_edge.planning.exam', 'deepmp_edge.planning.exam_workers', "
            "'deepmp_edge.sim', 'matplotlib', 'torch', 'deepmp_edge.demo', 'deepmp_edge.rehearsal') if m in sys.modules))")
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
