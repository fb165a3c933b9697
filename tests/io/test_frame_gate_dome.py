"""The committed frame gate's dome statistic (issue 11) on rendered frames: tall domes of the
held-out (shift) domain without its camera calibration error (the stress sets of
benchmarks/shift_without_calibration_sets.py: 68-74 mm high, 25-30 mm areolas or none, darker
skin, more depth holes) are refused by the dome statistic alone; fresh training-domain frames of
the tallest training domes (60-64 mm) pass. Seeds never used to fit, calibrate or develop the gate."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deepmp_edge.core.camera import camera_extrinsics
from deepmp_edge.core.frame_ood import PARTS
from deepmp_edge.io.frame_gate import FrameOutOfDistribution, load_frame_gate
from deepmp_edge.io.zoo import ZOO_DIR
from deepmp_edge.sim.domain import DOMAINS
from deepmp_edge.sim.placement import rtp_scene
from deepmp_edge.sim.render import render

TALL_SHIFT = replace(DOMAINS["shift"], name="tall-shift", calib_rot_deg=((0.0, 0.0),), calib_trans=((0.0, 0.0),),
                     height=((0.068, 0.074),))
TALL_TRAIN = replace(DOMAINS["train"], name="tall-train", height=((0.060, 0.064),))


@pytest.fixture(scope="module")
def gate():
    return load_frame_gate(ZOO_DIR)


def _frames(dom, n: int, seed: int):
    out = []
    for j in range(n):
        rng = np.random.default_rng([seed, j])
        sc = rtp_scene(rng, "ABCD"[j % 4], dom, camera_extrinsics(), None)
        fr = render(sc.phantom, rng, extrinsics=sc.true_extrinsics, clutter=list(sc.distractors), style=sc.style)
        out.append((fr.rgb, fr.depth, sc.phantom))
    return out


def test_tall_shift_domes_are_refused_by_the_dome_statistic(gate):
    assert gate.model.has_dome and gate.model.part_names == PARTS
    dome = PARTS.index("dome")
    for rgb, depth, ph in _frames(TALL_SHIFT, 4, 61231):
        p = gate.parts(rgb, depth)
        assert p[dome] > gate.threshold, (ph.height, ph.areola_contrast, p)
        with pytest.raises(FrameOutOfDistribution):
            gate.check(rgb, depth)


def test_the_tallest_training_domes_pass(gate):
    for rgb, depth, ph in _frames(TALL_TRAIN, 4, 61232):
        assert gate.score(rgb, depth) <= gate.threshold, ph.height
