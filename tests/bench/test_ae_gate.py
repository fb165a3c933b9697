"""The autoencoder gates' calibration (``deepmp_edge.bench.ae_gate``): the threshold's conformal
guarantee, and the statistic is what the planner asks of the model."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.bench.ae_gate import calibrated_entry, frame_statistics, wedge_pixels
from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.core.tasks import WPP_ANGLES
from deepmp_edge.planning.planner import OutOfDistribution, Planner

OLD = {"threshold": 0.01, "percentile": 99.5}


def test_the_threshold_is_the_conformal_rank_and_records_the_training_threshold():
    scores = np.r_[np.linspace(0.001, 0.02, 999), np.nan]  # NaN: a frame with no wedge target is left out
    e = calibrated_entry(OLD, scores, 0.99, seed=1, frames=1000, upstream={"FrameOutOfDistribution": 2})
    k = int(np.ceil(1000 * 0.99))  # n = 999 finite scores: k = ceil((n + 1) q)
    assert e["threshold"] == pytest.approx(np.sort(scores[:-1])[k - 1])
    assert e["calibration"]["conformal_false_refusal"]["expected"] == pytest.approx((1000 - k) / 1000)
    assert e["train_threshold"] == 0.01 and e["percentile"] == 99.5
    assert e["train_threshold_refused"]["k"] == int(np.sum(scores[:-1] > 0.01))
    assert e["calibration"]["refused_upstream"] == {"FrameOutOfDistribution": 2}
    again = calibrated_entry(e, scores, 0.99, seed=1, frames=1000, upstream={})
    assert again["train_threshold"] == 0.01  # a recalibration keeps the training threshold it replaced
    with pytest.raises(ValueError, match="too few"):
        calibrated_entry(OLD, scores[:50], 0.99, seed=1, frames=50, upstream={})


def test_fresh_in_domain_scores_are_refused_at_most_at_the_stated_rate():
    """Split conformal: over calibration draws, a fresh score exceeds the threshold with
    probability <= 1 - q. 400 draws of 499 calibration scores (q = 0.99, rate 1 %) from a
    skewed law, 2000 fresh scores each: the mean refused share stays under 1 % plus four
    standard errors, and a threshold at the 95th percentile instead would fail the check."""
    rng = np.random.default_rng(7)
    rates, loose = [], []
    for _ in range(400):
        cal = rng.lognormal(-5.0, 0.4, 499)
        fresh = rng.lognormal(-5.0, 0.4, 2000)
        thr = calibrated_entry(OLD, cal, 0.99, seed=0, frames=499, upstream={})["threshold"]
        rates.append(np.mean(fresh > thr))
        loose.append(np.mean(fresh > np.percentile(cal, 95)))
    se = np.std(rates) / np.sqrt(len(rates))
    assert np.mean(rates) <= 0.01 + 4 * se
    assert np.mean(loose) > 0.01 + 4 * se  # the check has the power to see a miscalibrated threshold


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner("cnn_residual", threads=1)


def test_the_statistic_is_the_largest_score_the_planner_would_judge(planner):
    res = frame_statistics({"cnn_residual": planner}, frames=2, seed=20261217)
    assert sorted(res["scores"]) == ["cnn_residual-rtp", "cnn_residual-wpp"]
    rng = np.random.default_rng(20261217)
    for i in range(2):
        _, rgb, depth = draw_task_scene(rng, "train", exam=(i % 2 == 0))
        perception = planner.perceive(planner.frame(rgb, depth))
        pixels = wedge_pixels(perception, planner.config)
        assert len(WPP_ANGLES) <= len(pixels) <= 4 * len(WPP_ANGLES)
        wpp = []
        for px in pixels:  # predict's own score, or the score it refused
            try:
                wpp.append(planner.predict(perception, "wpp", px).ood_score)
            except OutOfDistribution as exc:
                wpp.append(exc.score)
        assert res["scores"]["cnn_residual-wpp"][i] == max(wpp)
        try:
            rtp = planner.predict(perception, "rtp").ood_score
        except OutOfDistribution as exc:
            rtp = exc.score
        assert res["scores"]["cnn_residual-rtp"][i] == rtp
