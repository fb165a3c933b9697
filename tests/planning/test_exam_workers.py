"""An exam planned on worker processes is the exam planned in the caller's process."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from deepmp_edge.core.errors import InputError
from deepmp_edge.io.zoo import ZooError
from deepmp_edge.planning.exam import EXACT_STATE, plan_exam
from deepmp_edge.planning.exam_workers import ExamWorkers
from deepmp_edge.planning.planner import Planner
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene


@pytest.fixture(scope="module")
def scene():
    return render_scene(Phantom(0.43, -0.02, 0.5), np.random.default_rng(404))


def test_an_exam_on_two_workers_is_the_serial_exam(scene):
    rgb, depth = scene
    planner = Planner(threads=1)
    serial = plan_exam(planner, rgb, depth, allow_partial=True)
    with ExamWorkers(planner, workers=2) as workers:
        parallel = plan_exam(planner, rgb, depth, allow_partial=True, workers=workers)
        again = plan_exam(planner, rgb, depth, allow_partial=True, workers=workers)  # warm workers, same result
    assert len(serial.wedges) >= 6
    for exam in (parallel, again):
        assert [s.task for s in exam.segments] == [s.task for s in serial.segments]
        assert exam.skipped == serial.skipped
        assert [c.passed for c in exam.checks] == [c.passed for c in serial.checks]
        for a, b in zip(serial.segments, exam.segments):
            # the same computation in another process: floating-point summation order may differ
            assert a.safe.q.shape == b.safe.q.shape
            assert np.max(np.abs(a.safe.q - b.safe.q)) < 1e-6
        assert abs(exam.coverage - serial.coverage) < 1e-6
    for exam in (serial, parallel):  # every segment starts where the robot is after the one before
        gaps = [np.max(np.abs(b.safe.q[0] - a.safe.q[-1])) for a, b in zip(exam.segments, exam.segments[1:])]
        assert max(gaps) <= EXACT_STATE


def test_workers_refuse_bad_arguments():
    planner = Planner(threads=1)
    with pytest.raises(InputError, match="workers"):
        ExamWorkers(planner, workers=0)
    w = ExamWorkers(planner, workers=1)
    with pytest.raises(InputError, match="another planner"):
        w.map(Planner(threads=1), len, [((),)])
    assert w.map(planner, len, []) == []  # nothing to do starts no process


def _double(planner, x):
    return 2 * x


def test_workers_refuse_a_zoo_that_changed_after_the_planner_loaded_it(tmp_path):
    from deepmp_edge.io.signing import SIGNING_KEY_ENV, sign_manifest
    from deepmp_edge.io.zoo import ZOO_DIR

    zoo = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, zoo, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    sign_manifest(zoo, os.environ[SIGNING_KEY_ENV])  # the test lab's key (conftest), trusted
    planner = Planner(zoo_dir=zoo, threads=1)
    with ExamWorkers(planner, workers=1) as w:
        assert w.map(planner, _double, [(3,)]) == [6]  # a worker of the same zoo answers
    manifest = json.loads((zoo / "manifest.json").read_text())
    manifest["models"]["cnn_residual-wpp"]["departures"] += " (edited)"
    (zoo / "manifest.json").write_text(json.dumps(manifest))
    sign_manifest(zoo, os.environ[SIGNING_KEY_ENV])  # validly signed, but not what the planner checked
    with ExamWorkers(planner, workers=1) as w:
        with pytest.raises(ZooError, match="changed after the planner loaded it"):
            w.map(planner, _double, [(3,)])
