"""What the safety stage makes of each method's plans in ``bench accuracy``: acceptance, the
refusing stage and check, and the end error of the accepted plans (:func:`run_safety_stage`).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from deepmp_edge.bench.eval_set import EvalSet, pick
from deepmp_edge.bench.methods import MethodOutput
from deepmp_edge.core.metrics import end_distances_mm
from deepmp_edge.safety import PlanRefused, Scene, make_safe

__all__ = ["run_safety_stage"]


def run_safety_stage(out: MethodOutput, ev: EvalSet, safety_config, limit: int | None = None) -> dict:
    """Every predicted plan through :func:`deepmp_edge.safety.make_safe`; acceptance, reasons, AveED after.

    Each output goes to the stage as predicted: the planner's own conditioning on the measured
    skin (:mod:`deepmp_edge.planning.via_points`) is not applied, so this measures the networks'
    plans (``bench task`` measures the planner's).

    Returns
    -------
    dict with ``n``, ``accepted``, ``share``, ``reasons`` {stage: count}, ``checks`` {failed
    check: count}, ``ed_raw_mm`` / ``ed_safe_mm`` (mean over accepted samples, per group and
    overall), ``ms_p50``.
    """
    truth = ev.truth_for(out.config)
    chosen = np.zeros(len(ev), bool)
    chosen[pick(np.arange(len(ev)), limit)] = True
    reasons: Counter = Counter()
    checks: Counter = Counter()
    errors: Counter = Counter()
    ed_safe = np.full(len(ev), np.nan)
    times = []
    for i in np.flatnonzero(chosen):
        if not out.ok[i]:
            reasons["no plan (method failed)"] += 1
            continue
        scene = ev.scene(i)
        if not isinstance(scene, Scene):
            reasons["no scene" if scene is None else "scene: " + str(scene).split(":")[0]] += 1
            continue
        x = out.weights[i] if out.weights is not None else out.trajectory[i]
        t0 = time.perf_counter()
        try:
            plan = make_safe(x, ev.starts[i], scene, ev.task, safety_config, promp_config=out.config,
                                    weight_cov=out.weight_cov)
        except PlanRefused as exc:
            reasons[exc.stage] += 1
            for c in exc.report.failed()[:1]:
                checks[c.name] += 1
            continue
        except Exception as exc:  # a crash inside the safety stage is counted, not hidden
            reasons[f"safety-stage error ({type(exc).__name__})"] += 1
            errors[f"{type(exc).__name__}: {str(exc)[:160]}"] += 1
            continue
        finally:
            times.append(time.perf_counter() - t0)
        ed_safe[i] = end_distances_mm(plan.q[-1][None, None], truth[i, -1][None, None])[0]
    acc = np.isfinite(ed_safe)
    ed_raw = np.full(len(ev), np.nan)
    if out.ok.any():
        ed_raw[out.ok] = end_distances_mm(out.trajectory[out.ok], truth[out.ok])

    def by_group(v: np.ndarray) -> dict:
        res = {g: (float(np.mean(v[acc & (ev.groups == g)])) if np.any(acc & (ev.groups == g)) else None) for g in np.unique(ev.groups)}
        res["overall"] = float(np.mean(v[acc])) if acc.any() else None
        return res

    return {
        "n": int(chosen.sum()),
        "accepted": int(acc.sum()),
        "share": float(acc.sum() / chosen.sum()) if chosen.any() else None,
        "ed_raw_all_mm": float(np.nanmean(ed_raw[chosen])) if np.isfinite(ed_raw[chosen]).any() else None,
        "reasons": dict(reasons.most_common()),
        "checks": dict(checks.most_common()),
        "errors": dict(errors.most_common()),
        "ed_raw_mm": by_group(ed_raw),
        "ed_safe_mm": by_group(ed_safe),
        "ms_p50": float(np.median(times) * 1e3) if times else None,
    }
