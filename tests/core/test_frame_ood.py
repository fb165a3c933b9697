"""The frame-level OOD maths (deepmp_edge.core.frame_ood) on small synthetic frames: no zoo, no I/O."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deepmp_edge.core.frame_ood import (
    N_DESCRIPTOR,
    FrameOODConfig,
    FrameOODModel,
    block_mean,
    HEIGHT_LEVELS,
    calibrate,
    conformal_rank,
    fit_frame_ood,
    frame_descriptor,
    frame_features,
    frame_ood_parts,
    frame_ood_scores,
    largest_object,
    table_heights,
)

CFG = FrameOODConfig(rows=6, cols=8, components=4, stride=1)


def _frame(rng, dome: float | None = 0.05, colour=(0.8, 0.6, 0.5)):
    """A 60x80 frame: a tilted table at ~0.55 m, optionally a dome of height ``dome`` somewhere."""
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w]
    depth = 0.55 + 0.0004 * (u - w / 2) + rng.normal(0, 0.0005, (h, w))
    rgb = np.empty((h, w, 3))
    rgb[:] = 0.35 + rng.normal(0, 0.01, 3)
    if dome is not None:
        cu, cv, r = rng.uniform(25, 55), rng.uniform(20, 40), rng.uniform(12, 15)
        rr = np.hypot(u - cu, v - cv) / r
        inside = rr < 1
        depth = depth - np.where(inside, dome * rng.uniform(0.95, 1.05) * np.sqrt(np.clip(1 - rr ** 2, 0, 1)), 0.0)
        rgb[inside] = np.asarray(colour) + rng.normal(0, 0.02, 3)
        rgb[inside & (rr < 0.2)] *= 0.6  # the areola
    depth[rng.random((h, w)) < 0.01] = 0.0  # holes
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth


def _features(seed: int, n: int, **kw) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([frame_features(*_frame(rng, **kw), CFG) for _ in range(n)])


def test_block_mean_ignores_invalid_pixels_and_counts_them():
    vals = np.arange(16, dtype=float).reshape(4, 4, 1)
    valid = np.ones((4, 4), bool)
    valid[0, 0] = False
    means, counts = block_mean(vals, valid, 2, 2)
    assert counts.tolist() == [[3, 4], [4, 4]]
    assert means[0, 0, 0] == pytest.approx((1 + 4 + 5) / 3)
    assert means[1, 1, 0] == pytest.approx((10 + 11 + 14 + 15) / 4)


def test_table_heights_recover_a_box_on_a_tilted_table():
    v, u = np.mgrid[0:60, 0:80]
    depth = 1.0 / (2.0 - 0.004 * u - 0.002 * v)  # a tilted plane: inverse depth linear in the pixel
    depth[20:30, 30:40] -= 0.03  # a 3 cm box
    depth[5, 5] = 0.0
    h = table_heights(depth, stride=2)
    assert np.isnan(h[5, 5])
    assert np.nanmax(np.abs(h[40:, :])) < 1e-4
    assert np.allclose(h[22:28, 32:38], 0.03, atol=1e-3)


def test_features_have_the_documented_length():
    x = _features(0, 1)
    assert x.shape == (1, CFG.n_features) and CFG.n_features == 4 * 6 * 8 + N_DESCRIPTOR


def test_domes_pass_and_a_bare_table_a_flat_box_and_a_low_blob_are_refused():
    model = calibrate(fit_frame_ood(_features(1, 120), CFG), _features(2, 60), quantile=0.98)  # the largest of 60
    assert model.threshold is not None and model.n_val == 60
    fresh = frame_ood_scores(model, _features(3, 40))
    assert np.mean(fresh > model.threshold) <= 0.05  # in-domain frames pass
    table = frame_ood_scores(model, _features(4, 5, dome=None))
    low = frame_ood_scores(model, _features(5, 5, dome=0.02))
    blue = frame_ood_scores(model, _features(6, 5, colour=(0.1, 0.2, 0.9)))
    for s in (table, low, blue):
        assert np.all(s > model.threshold), (s, model.threshold)


def test_scores_are_the_largest_part_over_the_training_medians():
    x = _features(7, 60)
    model = fit_frame_ood(x, CFG)
    parts = frame_ood_parts(model, x)
    assert np.allclose(np.median(parts, axis=0), model.refs)
    assert np.allclose(frame_ood_scores(model, x), np.max(parts / model.refs, axis=1))


def test_round_trip_through_arrays_and_rejects_a_bad_layout():
    model = calibrate(fit_frame_ood(_features(8, 60), CFG), _features(9, 30), quantile=0.9)
    arrays = model.to_arrays()
    back = FrameOODModel.from_arrays(arrays)
    x = _features(10, 5)
    assert np.array_equal(frame_ood_scores(back, x), frame_ood_scores(model, x))
    assert back.threshold == model.threshold and back.config == model.config
    bad = dict(arrays, refs=np.array([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="> 0"):
        FrameOODModel.from_arrays(bad)
    with pytest.raises(ValueError, match="missing"):
        FrameOODModel.from_arrays({k: v for k, v in arrays.items() if k != "basis"})
    with pytest.raises(ValueError, match="format"):
        FrameOODModel.from_arrays(dict(arrays, format=np.array(7)))


def test_a_format_1_file_is_read_with_the_first_descriptor():
    model = calibrate(fit_frame_ood(_features(8, 60), replace(CFG, dome=False)), _features(9, 30), quantile=0.9)
    arrays = {k: v for k, v in model.to_arrays().items() if k != "descriptor"}
    old = FrameOODModel.from_arrays(dict(arrays, format=np.array(1)))
    assert old.config.descriptor == 1 and model.config.descriptor == 2
    with pytest.raises(ValueError, match="descriptor"):
        FrameOODModel.from_arrays(arrays)  # format 2 must say its descriptor


def test_calibrate_needs_enough_validation_frames_and_a_valid_quantile():
    model = fit_frame_ood(_features(11, 40), CFG)
    with pytest.raises(ValueError, match="at least 20"):
        calibrate(model, _features(12, 5))
    with pytest.raises(ValueError, match="too few"):
        calibrate(model, _features(12, 25), quantile=0.99)  # needs 99 frames
    with pytest.raises(ValueError, match="quantile"):
        calibrate(model, _features(12, 25), quantile=1.0)
    with pytest.raises(ValueError, match="more than"):
        fit_frame_ood(_features(13, 10), FrameOODConfig(rows=6, cols=8, components=4, stride=1))


def test_conformal_rank_bounds_the_refusal_rate_of_exchangeable_scores():
    """Split conformal: with the ceil((n+1)q)-th smallest of n validation scores as threshold, a
    fresh exchangeable score exceeds it with probability (n+1-k)/(n+1) <= 1-q, averaged over the
    validation draw; checked on 4000 draws of n = 200 normal scores (sd of the mean 0.0008)."""
    n, q = 200, 0.99
    k = conformal_rank(n, q)
    assert k == 199 and (n + 1 - k) / (n + 1) <= 1 - q
    rng = np.random.default_rng(0)
    val = np.sort(rng.normal(size=(4000, n)), axis=1)[:, k - 1]
    fresh = rng.normal(size=4000)
    rate = np.mean(fresh > val)
    assert abs(rate - (n + 1 - k) / (n + 1)) < 0.004, rate
    assert conformal_rank(999, 0.995) == 995
    with pytest.raises(ValueError, match="too few"):
        conformal_rank(100, 0.995)


def test_the_descriptor_summarises_the_largest_object_not_a_distractor_box():
    """A tall, blue box beside the dome (training distractors are up to 4 cm high) changes the
    format-1 descriptor's object colour and area, not the largest-object descriptor's."""
    rng = np.random.default_rng(21)
    rgb, depth = _frame(rng)
    box_rgb, box_depth = rgb.copy(), depth.copy()
    box_depth[45:57, 3:15] -= 0.035
    box_rgb[45:57, 3:15] = (30, 40, 200)
    for r, d in ((rgb, depth), (box_rgb, box_depth)):
        assert largest_object(table_heights(d, stride=2)).sum() > 300  # the dome, not the 144-px box
    new = frame_descriptor(rgb, depth, stride=1), frame_descriptor(box_rgb, box_depth, stride=1)
    old = frame_descriptor(rgb, depth, stride=1, version=1), frame_descriptor(box_rgb, box_depth, stride=1, version=1)
    colour = slice(len(HEIGHT_LEVELS), len(HEIGHT_LEVELS) + 6)  # object mean and sd of R, G, B
    assert np.max(np.abs(new[1][colour] - new[0][colour])) < 1e-9
    assert np.max(np.abs(old[1][colour] - old[0][colour])) > 0.05
