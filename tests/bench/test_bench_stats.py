"""Statistics of the accuracy benchmark and its trivial baselines (statistical tests, seeded)."""

from __future__ import annotations

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.claims import paired_claims
from deepmp_edge.bench.eval_set import EvalSet
from deepmp_edge.bench.methods import run_cell_mean, run_stay, run_target_lookup
from deepmp_edge.core.promp import ProMPConfig, weights_to_trajectory
from deepmp_edge.core.splits import Split


def test_bootstrap_interval_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    hits = 0
    for k in range(150):
        x = rng.exponential(2.0, 40)  # skewed, like end errors
        ci = stats.bootstrap_ci(x, n_boot=800, seed=k)
        hits += ci["lo"] <= 2.0 <= ci["hi"]
        assert ci["lo"] <= ci["mean"] <= ci["hi"] and ci["n"] == 40
    assert 0.85 <= hits / 150 <= 0.99
    assert stats.bootstrap_ci([np.nan])["mean"] is None


def test_paired_test_finds_a_real_difference_and_rarely_a_false_one():
    rng = np.random.default_rng(1)
    base = rng.exponential(10.0, 30)
    better = base - 2.0 + rng.normal(0, 1.0, 30)  # 2 mm better on every sample, paired
    t = stats.paired_test(better, base, n_boot=1000)
    assert t["verdict"] == "A better" and t["hi"] < 0 and t["p"] < 0.01
    false = 0
    for k in range(60):
        a = base + rng.normal(0, 1.0, 30)
        b = base + rng.normal(0, 1.0, 30)
        false += stats.paired_test(a, b, n_boot=500, seed=k)["verdict"] != "no difference shown (CI includes 0)"
    assert false / 60 <= 0.15
    # samples one method has no prediction for are dropped from both
    assert stats.paired_test(np.array([1.0, np.nan, 3.0]), np.array([2.0, 5.0, 4.0]))["n"] == 2


def test_auroc_matches_the_rank_definition():
    assert stats.auroc([3, 4, 5], [0, 1, 2]) == 1.0
    assert stats.auroc([0, 1], [2, 3]) == 0.0
    assert stats.auroc([1, 1], [1, 1]) == 0.5
    rng = np.random.default_rng(2)
    p, n = rng.normal(1, 1, 50), rng.normal(0, 1, 70)
    brute = np.mean([[float(a > b) + 0.5 * (a == b) for b in n] for a in p])
    assert abs(stats.auroc(p, n) - brute) < 1e-12
    assert stats.auroc([], [1.0]) is None


def _toy_eval() -> EvalSet:
    cfg = ProMPConfig.for_task("wpp")
    rng = np.random.default_rng(3)
    train_w = rng.normal(0, 0.1, (12, cfg.n_weights))
    train_groups = np.array(["I"] * 6 + ["II"] * 6)
    train_paths = np.array([1, 1, 1, 2, 2, 2] * 2)
    train_targets = rng.uniform(20, 230, (12, 2))
    test_w = train_w[[0, 7]] + 0.01
    n = 2
    return EvalSet(
        task="wpp", split=Split("toy", 0, np.arange(12), np.zeros(0, int), np.arange(12, 14)), index=np.arange(n),
        ids=["1_1_001", "2_2_001"], groups=np.array(["I", "II"]), config=cfg, trajectories=[],
        truth=weights_to_trajectory(test_w, cfg), starts=rng.normal(0, 0.3, (n, 7)),
        images256=np.zeros((n, 256, 256, 3), np.uint8), targets=train_targets[[4, 9]] + 0.5, rgb=[None] * n,
        depth=[None] * n, train_weights=train_w, train_images256=np.zeros((12, 256, 256, 3), np.uint8),
        train_groups=train_groups, train_paths=train_paths, train_targets=train_targets, paths=np.array([1, 2]),
        meta=[None] * n,
    )


def test_trivial_baselines_do_what_they_say():
    ev = _toy_eval()
    stay = run_stay(ev)
    assert np.allclose(stay.trajectory, ev.starts[:, None, :])
    cell = run_cell_mean(ev)
    np.testing.assert_allclose(cell.weights[0], ev.train_weights[:3].mean(axis=0))  # cell (I, 1)
    np.testing.assert_allclose(cell.weights[1], ev.train_weights[9:12].mean(axis=0))  # cell (II, 2)
    look = run_target_lookup(ev)
    np.testing.assert_allclose(look.weights, ev.train_weights[[4, 9]])


def test_paired_claims_compare_the_models_with_every_baseline():
    methods = {
        "cnn_residual-wpp": {"kind": "model", "metrics": {"per_sample": {"ed_mm": [1.0, 2.0, 3.0], "mse": [0.1, 0.2, 0.3]}}},
        "cnn-wpp": {"kind": "model", "metrics": {"per_sample": {"ed_mm": [5.0, 6.0, 7.0], "mse": [0.5, 0.6, 0.7]}}},
        "baseline:stay": {"kind": "baseline", "metrics": {"per_sample": {"ed_mm": [9.0, 9.0, None], "mse": [1, 1, None]}}},
    }
    claims = paired_claims(methods, "wpp")
    names = {(c["a"], c["b"], c["metric"]) for c in claims}
    assert ("cnn_residual-wpp", "cnn-wpp", "ed_mm") in names and ("cnn-wpp", "baseline:stay", "mse") in names
    res = next(c for c in claims if c["a"] == "cnn_residual-wpp" and c["b"] == "cnn-wpp" and c["metric"] == "ed_mm")
    assert res["mean_diff"] == -4.0 and res["n"] == 3
