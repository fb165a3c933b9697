"""The statistics behind ``bench accuracy``'s claims: the demonstrations' own noise floor
(:func:`noise_floor`) and paired tests of model against model and baseline (:func:`paired_claims`).
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.eval_set import QUICK_SEED, EvalSet, pick
from deepmp_edge.core.metrics import end_distances_mm, squared_errors
from deepmp_edge.core.promp import fit_weights, weights_to_trajectory
from deepmp_edge.sim.demonstrations import rtp_demo, wpp_demo
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.teacher import DemoError

__all__ = ["noise_floor", "paired_claims", "per_sample"]


def noise_floor(ds, ev: EvalSet, k: int) -> dict:
    """Demo-to-demo spread: a second demonstration of ``k`` test scenes (the phantom of their
    meta, a new teacher draw) against the recorded one.

    The pair's AveMSE is twice the per-demonstration variance, the error of an ideal model that
    predicts the conditional mean; AveED of the pair bounds the end error any model can be
    scored at against one demonstration.
    """
    have = np.array([i for i in range(len(ev)) if ev.meta[i] and "phantom" in ev.meta[i]], int)
    if len(have) == 0 or k <= 0:
        return {"n": 0, "note": "no ground-truth meta (real recordings): scenes cannot be re-demonstrated"}
    trajs, keep = [], []
    for i in pick(have, k):
        m = ev.meta[int(i)]
        rng = np.random.default_rng([QUICK_SEED, 77, int(i)])
        try:
            ph = Phantom.from_dict(m["phantom"])
            d = rtp_demo(ph, rng) if ev.task == "rtp" else wpp_demo(ph, int(m["path"]), rng)
        except (DemoError, ValueError, KeyError):
            continue
        trajs.append(d.q)
        keep.append(int(i))
    if not keep:
        return {"n": 0, "note": "no scene could be re-demonstrated"}
    second = weights_to_trajectory(fit_weights(trajs, ev.config), ev.config)
    first = ev.truth[keep]
    mse = squared_errors(second, first)
    ed = end_distances_mm(second, first)
    pair_mse = stats.bootstrap_ci(mse)
    return {"n": len(keep), "pair_mse": pair_mse, "pair_ed_mm": stats.bootstrap_ci(ed),
            "per_demo_mse": pair_mse["mean"] / 2.0,
            "note": "a second teacher draw of the same scene against the recorded demonstration"}


def per_sample(methods: dict, name: str, metric: str) -> np.ndarray | None:
    m = methods.get(name, {}).get("metrics")
    if not m or "per_sample" not in m:
        return None
    return np.array([np.nan if v is None else v for v in m["per_sample"][metric]], float)


def paired_claims(methods: dict, task: str) -> list[dict]:
    """Paired tests of the claims: residual vs plain CNN, deep-MP vs d-DMP, and every model
    against every trivial and learned baseline (per-sample end distance and MSE; A - B < 0
    means A is better)."""
    pairs = [(f"cnn_residual-{task}", f"cnn-{task}", "residual vs plain CNN"),
             (f"cnn_residual-{task}", f"ddmp-{task}", "deep-MP (residual CNN) vs d-DMP"),
             (f"cnn-{task}", f"ddmp-{task}", "deep-MP (CNN) vs d-DMP")]
    models = [k for k, v in methods.items() if v.get("kind") == "model"]
    for mid in models:
        for b in ("stay", "cell_mean", "target_lookup", "mean", "nearest", "classical", "classical_exact", "classical_calib"):
            pairs.append((mid, f"baseline:{b}", f"{mid} vs baseline {b}"))
    out = []
    for a, b, claim in pairs:
        for metric in ("ed_mm", "mse"):
            xa, xb = per_sample(methods, a, metric), per_sample(methods, b, metric)
            if xa is None or xb is None:
                continue
            out.append({"a": a, "b": b, "claim": claim, "metric": metric, **stats.paired_test(xa, xb)})
    return out
