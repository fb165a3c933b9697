"""The frame gate's dome statistic (issue 11, core.frame_ood format 3): a few descriptor values
modelled jointly, so a dome that is off in several related values at once (taller, darker, more
depth holes) is not averaged away with the descriptor's other values. Synthetic frames and
features only: no zoo, no I/O."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deepmp_edge.core.frame_ood import (
    DESCRIPTOR_NAMES,
    DOME_FEATURES,
    PARTS,
    FrameOODConfig,
    FrameOODModel,
    calibrate,
    conformal_rank,
    dome_index,
    fit_frame_ood,
    frame_features,
    frame_ood_parts,
    frame_ood_scores,
)

CFG = FrameOODConfig(rows=6, cols=8, components=4, stride=1)


def _frame(rng, height=(0.045, 0.060), skin=(0.8, 0.6, 0.5), areola=0.2, holes=0.01):
    """A 60x80 frame at ~0.55 m: a table and a dome (h = H (1 - s^2)^2, the phantom's profile) of
    height uniform in ``height``, its colour ``skin``, a darker areola of ``areola`` times its radius."""
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w]
    depth = 0.55 + 0.0004 * (u - w / 2) + rng.normal(0, 0.0005, (h, w))
    rgb = np.empty((h, w, 3))
    rgb[:] = rng.uniform(0.2, 0.5) + rng.normal(0, 0.03, 3)  # the table: its colour varies widely
    cu, cv, r = rng.uniform(30, 50), rng.uniform(25, 35), rng.uniform(16, 19)
    s2 = (np.hypot(u - cu, v - cv) / r) ** 2
    inside = s2 < 1
    depth = depth - np.where(inside, rng.uniform(*height) * np.clip(1 - s2, 0, 1) ** 2, 0.0)
    rgb[inside] = np.asarray(skin) * rng.uniform(0.9, 1.1) + rng.normal(0, rng.uniform(0.01, 0.08), (inside.sum(), 3))
    rgb[inside & (s2 < areola ** 2)] *= 0.6
    depth[rng.random((h, w)) < rng.uniform(0.5, 1.5) * holes] = 0.0
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth


def _features(seed: int, n: int, **kw) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([frame_features(*_frame(rng, **kw), CFG) for _ in range(n)])


@pytest.fixture(scope="module")
def model():
    return calibrate(fit_frame_ood(_features(1, 150), CFG), _features(2, 99), quantile=0.99)  # the largest of 99


def test_dome_features_name_descriptor_values():
    idx = dome_index()
    assert [DESCRIPTOR_NAMES[i] for i in idx] == list(DOME_FEATURES)
    assert "area > 70 mm" not in DOME_FEATURES  # floored on nearly every training frame
    with pytest.raises(ValueError, match="unknown"):
        dome_index(("area > 4 mm", "nipple size"))


def test_the_dome_statistic_refuses_a_tall_dark_dome_and_passes_fresh_domes(model):
    """A dome taller than every fitted one (72 vs 45-60 mm), darker, with a larger areola and 2.5x
    the depth holes: the dome statistic alone is above the threshold; fresh in-domain domes pass.
    (Its advantage over the 22-value descriptor statistic on rendered frames, with the committed
    zoo: tests/io/test_frame_gate_dome.py.)"""
    assert model.has_dome and model.part_names == PARTS and len(model.refs) == 4
    fresh = frame_ood_scores(model, _features(3, 40))
    assert np.mean(fresh > model.threshold) <= 0.05
    tall = frame_ood_parts(model, _features(4, 6, height=(0.07, 0.072), skin=(0.64, 0.48, 0.40), areola=0.4,
                                            holes=0.025)) / model.refs
    assert np.all(tall[:, PARTS.index("dome")] > model.threshold), (tall, model.threshold)


def test_the_threshold_of_the_four_statistics_is_conformal():
    """Split conformal on the largest of the four ratios: with the k-th smallest of n = 199
    validation scores as threshold (q = 0.99, k = 198), a fresh exchangeable frame is refused with
    probability (n + 1 - k) / (n + 1) = 1 %, averaged over the validation draw: 300 validation
    draws x 100 fresh frames of heavy-tailed (Student t, 3 dof) features, sd of the mean 0.06 %."""
    rng = np.random.default_rng(5)
    d = CFG.n_features
    xf = rng.standard_t(3, size=(300, d))
    fit = fit_frame_ood(xf, CFG)
    assert frame_ood_parts(fit, xf[:2]).shape == (2, 4)
    n, q = 199, 0.99
    k = conformal_rank(n, q)
    scores = frame_ood_scores(fit, rng.standard_t(3, size=(300 * (n + 100), d))).reshape(300, n + 100)
    thr = np.sort(scores[:, :n], axis=1)[:, k - 1]
    rate = float(np.mean(scores[:, n:] > thr[:, None]))
    assert abs(rate - (n + 1 - k) / (n + 1)) < 0.0025, rate


def test_format_3_round_trip_and_a_gate_without_the_dome_is_written_as_format_2(model):
    arrays = model.to_arrays()
    assert int(arrays["format"]) == 3 and arrays["dome_index"].tolist() == dome_index().tolist()
    back = FrameOODModel.from_arrays(arrays)
    x = _features(6, 5)
    assert np.array_equal(frame_ood_scores(back, x), frame_ood_scores(model, x))
    assert back.config == model.config and back.config.dome_shrinkage == CFG.dome_shrinkage
    with pytest.raises(ValueError, match="missing dome_precision"):
        FrameOODModel.from_arrays({k: v for k, v in arrays.items() if k != "dome_precision"})
    with pytest.raises(ValueError, match="dome_index"):
        FrameOODModel.from_arrays(dict(arrays, dome_index=np.array([0, 0, *arrays["dome_index"][2:]])))
    with pytest.raises(ValueError, match="shape"):
        FrameOODModel.from_arrays(dict(arrays, refs=arrays["refs"][:3]))
    plain = fit_frame_ood(_features(1, 150), replace(CFG, dome=False))
    a2 = plain.to_arrays()
    assert int(a2["format"]) == 2 and not any(k.startswith("dome") for k in a2)
    back2 = FrameOODModel.from_arrays(a2)
    assert not back2.has_dome and back2.part_names == PARTS[:3] and frame_ood_parts(back2, x).shape == (5, 3)
    # the dome statistic leaves the other three as they were
    assert np.allclose(frame_ood_parts(plain, x), frame_ood_parts(fit_frame_ood(_features(1, 150), CFG), x)[:, :3])
