"""The generated model card states the paper's claims as the direction of two means, never as a
verdict: a card holds no per-sample errors, so it cannot test a claim (issue 11)."""

from __future__ import annotations

import copy

from deepmp_edge.export.model_card import render_model_card
from deepmp_edge.io.zoo import ZOO_DIR, load_manifest


def _claims(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if "(the paper's claim)" in ln]


def test_claims_give_the_direction_of_the_means_and_point_to_the_paired_tests():
    manifest = load_manifest(ZOO_DIR)
    m = copy.deepcopy(manifest)
    res, cnn = m["models"]["cnn_residual-rtp"]["metrics"]["overall"], m["models"]["cnn-rtp"]["metrics"]["overall"]
    res.update(ave_mse=0.001, ave_ed_mm=5.0)
    cnn.update(ave_mse=0.002, ave_ed_mm=6.0)
    lines = _claims(render_model_card(m))
    rtp = next(ln for ln in lines if "plain CNN on RTP" in ln)
    assert "means are lower on both" in rtp and "not a test" in rtp and "bench accuracy" in rtp
    res.update(ave_mse=0.003)
    rtp = next(ln for ln in _claims(render_model_card(m)) if "plain CNN on RTP" in ln)
    assert "higher AveMSE, lower AveED" in rtp
    assert all("**holds**" not in ln and "does not hold" not in ln for ln in _claims(render_model_card(manifest)))
