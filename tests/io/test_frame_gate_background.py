"""Issue 12: the frame gate begun on a thread of its own (``FrameGate.start_check``, for the planner
to run it beside the rest of perception) judges exactly as ``FrameGate.check``: the same score, the
same refusal with the same message; a failure inside the thread reaches the caller; no thread is
left behind."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deepmp_edge.bench.ood import non_phantom_frames
from deepmp_edge.core.camera import camera_extrinsics
from deepmp_edge.core.background import Background
from deepmp_edge.io.frame_gate import FrameOutOfDistribution, load_frame_gate
from deepmp_edge.io.zoo import ZOO_DIR
from deepmp_edge.sim.domain import DOMAINS
from deepmp_edge.sim.placement import rtp_scene
from deepmp_edge.sim.render import render


@pytest.fixture(scope="module")
def gate():
    return load_frame_gate(ZOO_DIR)


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name.startswith("deepmp-edge-background")}


def test_start_check_scores_and_refuses_as_check(gate):
    rng = np.random.default_rng([8140, 0])
    sc = rtp_scene(rng, "B", DOMAINS["train"], camera_extrinsics(), None)
    fr = render(sc.phantom, rng, extrinsics=sc.true_extrinsics, clutter=list(sc.distractors), style=sc.style)
    pending = gate.start_check(fr.rgb, fr.depth, "cnn_residual-rtp")
    assert pending.result() == gate.check(fr.rgb, fr.depth, "cnn_residual-rtp") <= gate.threshold
    for kind, frames in non_phantom_frames(1, 8141, "train").items():
        rgb, depth = frames[0]
        with pytest.raises(FrameOutOfDistribution) as want:
            gate.check(rgb, depth, "cnn_residual-rtp")
        pending = gate.start_check(rgb, depth, "cnn_residual-rtp")
        with pytest.raises(FrameOutOfDistribution) as got:
            pending.result()
        assert str(got.value) == str(want.value) and got.value.score == want.value.score, kind
    assert not _threads()


def test_background_hands_back_values_and_failures():
    assert Background(np.add, 2, 3).result() == 5
    failing = Background(np.zeros, -1)  # negative dimensions: ValueError inside the thread
    failing.wait()
    with pytest.raises(ValueError):
        failing.result()
    started = threading.Event()

    def slow():
        started.set()
        return "done"

    work = Background(slow)
    assert started.wait(5) and work.result() == "done"
    assert not _threads()
