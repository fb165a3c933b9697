"""Dataset splits (85/15 and WPP1-WPP10) and the paper's metrics (AveMSE, AveED)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.metrics import end_distances_mm, group_metrics, squared_errors
from deepmp_edge.core.robot import CONTACT_FRAME, HOME, forward_kinematics
from deepmp_edge.core.splits import SPLIT_NAMES, WPP_PATHS, make_split, random_split, wpp_split

RTP_GROUPS = np.array(["A"] * 292 + ["B"] * 128 + ["C"] * 73 + ["D"] * 52)
WPP_CONF = np.repeat(["I", "II", "III", "IV"], 217)  # 31 trials x 7 paths per configuration
WPP_PATH = np.tile(np.repeat(np.arange(1, 8), 31), 4)


def _disjoint_cover(split, n):
    parts = [split.train, split.val, split.test]
    joined = np.concatenate(parts)
    assert len(np.unique(joined)) == len(joined), "parts overlap"
    return set(joined.tolist()) <= set(range(n))


def test_random_split_is_85_15_with_a_quarter_of_train_for_validation():
    s = random_split(RTP_GROUPS, seed=0)
    assert _disjoint_cover(s, len(RTP_GROUPS)) and sum(s.sizes().values()) == 545
    assert s.sizes()["test"] == pytest.approx(0.15 * 545, abs=3)
    assert s.sizes()["val"] == pytest.approx(0.25 * (545 - s.sizes()["test"]), abs=3)
    for g, count in zip("ABCD", (292, 128, 73, 52)):  # stratified: every region in every part
        assert np.sum(RTP_GROUPS[s.test] == g) == pytest.approx(0.15 * count, abs=1)
        assert np.sum(RTP_GROUPS[s.val] == g) >= 1


def test_splits_are_seeded():
    a, b, c = random_split(RTP_GROUPS, 3), random_split(RTP_GROUPS, 3), random_split(RTP_GROUPS, 4)
    np.testing.assert_array_equal(a.test, b.test)
    np.testing.assert_array_equal(a.val, b.val)
    assert not np.array_equal(a.test, c.test)


@pytest.mark.parametrize("name", [n for n in SPLIT_NAMES if n != "random"])
def test_wpp_splits_hold_out_the_papers_paths(name):
    s = wpp_split(name, WPP_PATH, WPP_CONF, seed=0)
    assert _disjoint_cover(s, len(WPP_PATH))
    train_paths, test_paths, halved = WPP_PATHS[name]
    assert set(WPP_PATH[s.test]) == set(test_paths)
    seen = set(WPP_PATH[np.concatenate([s.train, s.val])])
    if halved:
        assert seen == set(train_paths) | set(test_paths)
        held = np.isin(WPP_PATH, test_paths).sum()
        assert len(s.test) == pytest.approx(held / 2, abs=len(test_paths) * 4)
    else:
        assert seen == set(train_paths)
        assert len(s.test) == np.isin(WPP_PATH, test_paths).sum()
    unused = set(range(1, 8)) - set(train_paths) - set(test_paths)
    assert not (set(WPP_PATH[np.concatenate([s.train, s.val, s.test])]) & unused)
    assert len(s.val) == pytest.approx(0.25 * (len(s.train) + len(s.val)), abs=4)


def test_make_split_by_name_and_its_errors():
    assert make_split("WPP9", WPP_CONF, WPP_PATH).name == "WPP9"
    assert make_split("random", RTP_GROUPS).name == "random"
    with pytest.raises(ValueError, match="path numbers"):
        make_split("WPP1", RTP_GROUPS)
    with pytest.raises(ValueError, match="split"):
        make_split("WPP11", WPP_CONF, WPP_PATH)


def _reaches(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, 150)[None, :, None]
    goal = HOME + rng.normal(0, 0.2, (n, 7))
    return HOME + (goal - HOME)[:, None, :] * s


def test_ave_mse_of_a_constant_offset_is_its_square():
    truth = _reaches(4, 0)
    np.testing.assert_allclose(squared_errors(truth + 0.05, truth), 0.0025)
    np.testing.assert_allclose(squared_errors(truth, truth), 0.0)


def test_end_distance_is_the_contact_frame_distance_at_the_last_sample():
    truth = _reaches(3, 1)
    pred = truth.copy()
    pred[:, -1, 0] += 0.1  # rotate the base joint at the end only
    pos_p, _ = forward_kinematics(pred[:, -1], CONTACT_FRAME)
    pos_t, _ = forward_kinematics(truth[:, -1], CONTACT_FRAME)
    ed = end_distances_mm(pred, truth)
    np.testing.assert_allclose(ed, 1000 * np.linalg.norm(pos_p - pos_t, axis=1))
    radius = 1000 * np.linalg.norm(pos_t[:, :2], axis=1)  # a base rotation moves the point on a circle
    np.testing.assert_allclose(ed, 2 * radius * np.sin(0.05), rtol=1e-6)
    assert np.all(end_distances_mm(truth, truth) < 1e-9)


def test_group_metrics_per_region_and_overall():
    truth = _reaches(6, 2)
    pred = truth + np.array([0.0, 0.0, 0.1, 0.1, 0.2, 0.2])[:, None, None]
    m = group_metrics(pred, truth, np.array(["B", "B", "A", "A", "IV", "IV"]))
    assert list(m["test"]) == ["A", "B", "IV"]
    assert m["test"]["B"]["ave_mse"] == 0 and m["test"]["B"]["ave_ed_mm"] < 1e-9
    assert m["test"]["A"]["ave_mse"] == pytest.approx(0.01) and m["test"]["IV"]["ave_mse"] == pytest.approx(0.04)
    assert m["overall"]["n"] == 6 and m["overall"]["ave_mse"] == pytest.approx(0.05 / 3)
    assert m["test"]["IV"]["ave_ed_mm"] > m["test"]["A"]["ave_ed_mm"] > 0
    assert list(group_metrics(truth, truth, np.array(["IV", "II", "I", "III", "I", "II"]))["test"]) == ["I", "II", "III", "IV"]
