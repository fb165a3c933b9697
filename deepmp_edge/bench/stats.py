"""Statistics of the accuracy benchmark: bootstrap confidence intervals, paired tests, AUROC.

Pure numpy, seeded (the same inputs give the same intervals). Per-sample errors are treated as
independent draws of the test distribution; intervals are percentile bootstrap intervals of the
mean, paired comparisons bootstrap the mean of the per-sample differences and add a sign-flip
permutation p-value (two-sided).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bootstrap_ci", "paired_test", "auroc", "proportion_ci", "N_BOOT"]

#: Bootstrap resamples of every interval.
N_BOOT = 2000


def bootstrap_ci(x: np.ndarray, level: float = 0.95, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Mean of ``x`` (NaNs dropped) with its percentile bootstrap interval.

    Returns
    -------
    dict ``{"mean", "lo", "hi", "sd", "n"}`` (None entries for an empty sample)
    """
    v = np.asarray(x, float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": None, "lo": None, "hi": None, "sd": None, "n": 0}
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (n_boot, len(v)))].mean(axis=1)
    a = (1.0 - level) / 2.0
    return {"mean": float(v.mean()), "lo": float(np.quantile(means, a)), "hi": float(np.quantile(means, 1 - a)),
            "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


def paired_test(a: np.ndarray, b: np.ndarray, level: float = 0.95, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Is method A's per-sample error lower than B's on the same samples?

    Parameters
    ----------
    a, b : arrays, shape (n,), per-sample errors of the two methods (NaN where one has none;
        such samples are dropped from both)

    Returns
    -------
    dict ``{"mean_diff" (a - b), "lo", "hi", "p", "n", "verdict"}``; the verdict says which is
    better only when the interval of the difference excludes zero.
    """
    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape:
        raise ValueError(f"a, b: expected one shape, got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    if len(d) < 2:
        return {"mean_diff": None, "lo": None, "hi": None, "p": None, "n": int(len(d)), "verdict": "too few samples"}
    ci = bootstrap_ci(d, level, n_boot, seed)
    rng = np.random.default_rng(seed + 1)
    flips = rng.choice([-1.0, 1.0], (n_boot, len(d)))
    null = np.abs((flips * d).mean(axis=1))
    p = float((1 + np.sum(null >= abs(d.mean()) - 1e-15)) / (n_boot + 1))
    if ci["hi"] < 0:
        verdict = "A better"
    elif ci["lo"] > 0:
        verdict = "B better"
    else:
        verdict = "no difference shown (CI includes 0)"
    return {"mean_diff": ci["mean"], "lo": ci["lo"], "hi": ci["hi"], "p": p, "n": ci["n"], "verdict": verdict}


def auroc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """Area under the ROC curve of scores: P(a positive scores above a negative), ties 1/2.

    Parameters
    ----------
    positive : scores that should be high (out-of-distribution frames)
    negative : scores that should be low (in-distribution frames)
    """
    p = np.asarray(positive, float)
    n = np.asarray(negative, float)
    p, n = p[np.isfinite(p)], n[np.isfinite(n)]
    if len(p) == 0 or len(n) == 0:
        return None
    greater = (p[:, None] > n[None, :]).sum()
    ties = (p[:, None] == n[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(p) * len(n)))


def proportion_ci(k: int, n: int, z: float = 1.959964) -> dict:
    """Share ``k / n`` with its Wilson score 95 % interval (sensible at k = 0 or k = n).

    Returns
    -------
    dict ``{"share", "lo", "hi", "k", "n"}`` (None entries when n = 0)
    """
    k, n = int(k), int(n)
    if n <= 0:
        return {"share": None, "lo": None, "hi": None, "k": k, "n": n}
    if not 0 <= k <= n:
        raise ValueError(f"k: expected 0 <= k <= n = {n}, got {k}")
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return {"share": p, "lo": float(max(0.0, mid - half)), "hi": float(min(1.0, mid + half)), "k": k, "n": n}
