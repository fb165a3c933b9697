"""The committed zoo's frame-level OOD gate (deepmp_edge.io.frame_gate) and its planner hook.

Frames never used to fit or calibrate it: fresh training-domain scenes (seed 8128) must pass,
the non-phantom frames (bare table, a box, a hand-like blob; both looks) must be refused, and a
changed statistics file or manifest must be refused before numpy reads it.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from deepmp_edge.bench.ood import non_phantom_frames
from deepmp_edge.core.camera import camera_extrinsics
from deepmp_edge.core.errors import EXIT_REFUSED, Refusal
from deepmp_edge.io.frame_gate import FRAME_OOD_KEY, FrameOutOfDistribution, check_frame, load_frame_gate, write_frame_gate
from deepmp_edge.io.signing import sign_manifest
from deepmp_edge.io.zoo import ZOO_DIR, TamperedModelError, UntrustedZooError, ZooError
from deepmp_edge.sim.domain import DOMAINS
from deepmp_edge.sim.placement import rtp_scene
from deepmp_edge.sim.render import render


@pytest.fixture(scope="module")
def gate():
    return load_frame_gate(ZOO_DIR)


def _training_frames(n: int, seed: int):
    out = []
    for j in range(n):
        rng = np.random.default_rng([seed, j])
        sc = rtp_scene(rng, "ABCD"[j % 4], DOMAINS["train"], camera_extrinsics(), None)
        fr = render(sc.phantom, rng, extrinsics=sc.true_extrinsics, clutter=list(sc.distractors), style=sc.style)
        out.append((fr.rgb, fr.depth))
    return out


def test_fresh_training_domain_frames_pass(gate):
    scores = [gate.check(r, d) for r, d in _training_frames(6, 8128)]
    assert max(scores) <= gate.threshold


@pytest.mark.parametrize("look", ["train", "plain"])
def test_non_phantom_frames_are_refused_with_the_score_and_threshold(gate, look):
    frames = non_phantom_frames(2, 8129, look)
    for kind, fr in frames.items():
        for rgb, depth in fr:
            with pytest.raises(FrameOutOfDistribution) as info:
                gate.check(rgb, depth, "cnn_residual-rtp")
            exc = info.value
            assert isinstance(exc, Refusal) and exc.exit_code == EXIT_REFUSED
            assert exc.score > exc.threshold == gate.threshold, kind
            msg = str(exc)
            assert "\n" not in msg and f"{exc.threshold:.3g}" in msg and f"{exc.score:.3g}" in msg
            assert msg.startswith("out of distribution for cnn_residual-rtp: frame OOD score")


def test_check_frame_scores_like_the_gate_and_refuses_a_table_only_frame(gate):
    (rgb, depth), = _training_frames(1, 8130)
    assert check_frame(ZOO_DIR, rgb, depth) == pytest.approx(gate.score(rgb, depth))
    table_rgb, table_depth = non_phantom_frames(1, 8131, "train")["table only"][0]
    with pytest.raises(FrameOutOfDistribution):
        check_frame(ZOO_DIR, table_rgb, table_depth)


def _zoo_copy(tmp_path):
    zoo = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, zoo)
    return zoo


def test_a_tampered_statistics_file_is_refused(tmp_path):
    zoo = _zoo_copy(tmp_path)
    entry = json.loads((zoo / "manifest.json").read_text())[FRAME_OOD_KEY]
    path = zoo / entry["file"]
    data = bytearray(path.read_bytes())
    data[-100] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(TamperedModelError, match="sha256"):
        load_frame_gate(zoo)
    with pytest.raises(TamperedModelError):
        check_frame(zoo, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32))


def test_a_changed_threshold_in_the_manifest_breaks_its_signature(tmp_path):
    zoo = _zoo_copy(tmp_path)
    man = json.loads((zoo / "manifest.json").read_text())
    man[FRAME_OOD_KEY]["threshold"] = 1e9
    (zoo / "manifest.json").write_text(json.dumps(man, indent=1) + "\n")
    with pytest.raises(UntrustedZooError):
        load_frame_gate(zoo)


def test_a_zoo_without_the_gate_is_refused(tmp_path, lab_zoo_key):
    zoo = _zoo_copy(tmp_path)
    man = json.loads((zoo / "manifest.json").read_text())
    del man[FRAME_OOD_KEY]
    (zoo / "manifest.json").write_text(json.dumps(man, indent=1) + "\n")
    sign_manifest(zoo, lab_zoo_key)
    with pytest.raises(ZooError, match="no frame OOD gate"):
        load_frame_gate(zoo)


def test_the_planner_refuses_a_frame_the_gate_refuses(tmp_path, lab_zoo_key, gate):
    """The hook in Planner.perceive: a zoo whose gate threshold is below every frame's score
    refuses an ordinary frame that perception accepts (exit 3, FrameOutOfDistribution)."""
    from dataclasses import replace

    from deepmp_edge.planning.planner import Planner

    zoo = _zoo_copy(tmp_path)
    write_frame_gate(zoo, replace(gate.model, threshold=1e-3), {"note": "test: refuses everything"})
    sign_manifest(zoo, lab_zoo_key)
    (rgb, depth), = _training_frames(1, 8132)
    planner = Planner(zoo_dir=zoo, threads=1)
    with pytest.raises(FrameOutOfDistribution, match="threshold 0.001"):
        planner.perceive(planner.frame(rgb, depth))
    ok = Planner(threads=1)  # the committed gate lets the same frame through
    assert ok.predict(ok.perceive(ok.frame(rgb, depth)), "rtp").trajectory.shape[1] == 7
