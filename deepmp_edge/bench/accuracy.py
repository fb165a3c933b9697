"""``bench accuracy``: the paper's Table 1 (RTP-RGBD) and Table 2 (WPP) beside ours, the baselines,
and what the safety stage does to each method's plans.

Protocol
--------
- Data: the generated datasets under ``data_root/<dataset>`` (``data/rtp-rgbd``, ``data/wpp``,
  the zoo build's folders), generated with the zoo cards' dataset seed when absent.
- Test samples: :func:`deepmp_edge.core.splits.make_split` with the split name and seed each zoo
  card records, so every model is scored on samples it never saw; the split sizes are checked
  against the card's. WPP is also split by the paper's experiments WPP9 and WPP4; a zoo model
  appears in those rows only if it was trained on that split (otherwise its test set would
  contain its own training samples).
- Metrics: :func:`deepmp_edge.core.metrics.group_metrics` (AveMSE rad^2, AveED mm) of the ONNX
  model's trajectory against the ProMP reconstruction of the demo, per region A-D or
  configuration I-IV.
- Safety: every method's output goes through :func:`deepmp_edge.safety.make_safe` with the start state
  (HOME for RTP, the demo's first sample for WPP: the robot's state at the nipple), the scene
  from the sample's depth image (:func:`deepmp_edge.safety.scene_from_depth`) and the model card's residual
  covariance. WPP samples carry no depth: their scene comes from a home RGB-D frame rendered
  with the project's renderer (:func:`deepmp_edge.sim.render_scene`) for the phantom recorded
  in the sample's ground-truth ``meta`` (one frame per configuration; the phantom is fixed per
  configuration). AveED after safety is the contact distance of the plan's last 1 kHz sample.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from deepmp_edge.bench import baselines as bl
from deepmp_edge.bench.acceptance import run_safety_stage
from deepmp_edge.bench.claims import noise_floor, paired_claims
from deepmp_edge.bench.eval_set import QUICK_SEED, EvalSet, Log, build_eval_set, load_task_dataset
from deepmp_edge.bench.methods import (
    MethodOutput,
    method_metrics,
    run_cell_mean,
    run_classical,
    run_classical_calibrated,
    run_classical_exact,
    run_mean,
    run_model,
    run_nearest,
    run_stay,
    run_target_lookup,
)
from deepmp_edge.bench.ood import ood_gate, shift_domain
from deepmp_edge.bench.tables import zoo_cards
from deepmp_edge.core.paper import PAPER_SOURCE, PAPER_TABLE1, PAPER_TABLE2
from deepmp_edge.core.promp import ProMPConfig, trajectory_to_weights
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.zoo import TASK_MODELS, load_model
from deepmp_edge.safety import SafetyConfig

__all__ = ["AccuracyOptions", "run_accuracy", "select_models"]


@dataclass(frozen=True)
class AccuracyOptions:
    """What ``bench accuracy`` evaluates.

    Attributes
    ----------
    quick : bool
        CI mode: ``quick_samples`` test samples per split, at most ``quick_models`` zoo models,
        no extra WPP experiment splits.
    wpp_experiments : tuple of str
        The paper's WPP experiments of Table 2.
    with_safety : bool
        Run every plan through the safety stage.
    safety_samples : int or None
        At most this many test samples (evenly spread over the sorted test indices, so over
        every group) go through the safety stage per split and method (about 0.1-0.6 s each on
        2 cores); None: all. Quick mode runs all of its samples.
    threads : int or None
        onnxruntime intra-op threads.
    shift_samples : dict task -> int, held-out-domain samples (generated when the folder is absent;
        an existing folder is used whole)
    shift_root : str or None, folder holding the held-out-domain ``rtp-rgbd/`` and ``wpp/``
        (default ``data_root/shift``)
    """

    quick: bool = False
    quick_samples: int = 8
    quick_models: int = 2
    wpp_experiments: tuple[str, ...] = ("WPP9", "WPP4")
    with_safety: bool = True
    safety_samples: int | None = 48
    threads: int | None = None
    chunk: int = 16
    floor_samples: int = 24
    ood_frames: int = 6
    shift_samples: dict = field(default_factory=lambda: {"rtp": 48, "wpp": 56})
    shift_root: str | None = None


def _card_seed(cards: list[dict], key: str, default: int = 0) -> int:
    for c in cards:
        v = c.get("training", {}).get(key)
        if v is not None:
            return int(v)
    return default


def select_models(manifest_models: dict, opts: AccuracyOptions) -> tuple[dict[str, list[str]], list[str]]:
    """Zoo model ids to evaluate per task (paper order) and the ids missing from the zoo."""
    chosen = {t: [f"{m}-{t}" for m in names if f"{m}-{t}" in manifest_models] for t, names in TASK_MODELS.items()}
    missing = [f"{m}-{t}" for t, names in TASK_MODELS.items() for m in names if f"{m}-{t}" not in manifest_models]
    if opts.quick:
        budget, picked = opts.quick_models, {t: [] for t in chosen}
        for k in range(max((len(v) for v in chosen.values()), default=0)):  # round robin over tasks
            for t in chosen:
                if budget and k < len(chosen[t]):
                    picked[t].append(chosen[t][k])
                    budget -= 1
        chosen = picked
    return chosen, missing


def _method_result(kind: str, out: MethodOutput, ev: EvalSet, safety_config, limit: int | None, extra: dict | None = None) -> dict:
    res = {"kind": kind, "metrics": method_metrics(out, ev), "n": int(len(ev)), "failed": int((~out.ok).sum()),
           "failures": dict(out.failures), "note": out.note}
    if out.ood is not None:
        res["ood_refused"] = int(np.sum(~(out.ood <= out.ood_threshold))) if out.ood_threshold is not None else None
        res["ood_scores"] = [float(v) for v in out.ood]
    if safety_config is not None:
        res["safety"] = run_safety_stage(out, ev, safety_config, limit)
    res.update(extra or {})
    return res


def run_accuracy(zoo_dir: Path, data_root: Path, opts: AccuracyOptions = AccuracyOptions(), log: Log = lambda s: None) -> dict:
    """Evaluate every zoo model and the three baselines; return the JSON-able results."""
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    notes: list[str] = []
    manifest = zoo_cards(zoo_dir, notes)
    chosen, missing = select_models(manifest, opts)
    safety_config = None
    if opts.with_safety:
        safety_config = SafetyConfig.load()
    evaluations = []
    for task in ("rtp", "wpp"):
        cards = [manifest[m] for m in chosen[task]]
        cfg = ProMPConfig.from_dict(cards[0]["promp"]) if cards and "promp" in cards[0] else ProMPConfig.for_task(task)
        seed = _card_seed(cards, "dataset_seed", _card_seed(cards, "seed", 0))
        ds, fresh = load_task_dataset(task, data_root, seed, cfg, log, quick=opts.quick)
        if fresh:
            notes.append(f"quick: {task} evaluated on {len(ds.ids)} fresh scenes (seed {QUICK_SEED}, not the training "
                         "dataset); baselines fitted on their training split")
        # (split name, split seed) -> models trained on it
        plan: dict[tuple[str, int], list[str]] = {}
        if fresh:  # one random split of the fresh set for every model
            plan[("random", 0)] = list(chosen[task])
        for mid in chosen[task] if not fresh else ():
            tr = manifest[mid].get("training", {})
            plan.setdefault((str(tr.get("split", "random")), int(tr.get("split_seed", tr.get("seed", 0)))), []).append(mid)
        split_seed = _card_seed(cards, "split_seed", _card_seed(cards, "seed", 0))
        default = ("random", split_seed) if task == "rtp" else ("WPP9", split_seed)
        if not plan:
            plan[default] = []
        if task == "wpp" and not opts.quick:
            for name in opts.wpp_experiments:
                plan.setdefault((name, split_seed), [])
        encoder_src = None
        for mid in [f"ae-{task}", *chosen[task], *(m for m in manifest if m.endswith(f"-{task}"))]:
            if mid in manifest:
                encoder_src = Path(zoo_dir) / manifest[mid]["file"]
                break
        encoder = bl.Encoder(encoder_src, opts.threads)
        for (split_name, split_seed_k), mids in plan.items():
            try:
                split = make_split(split_name, ds.groups, ds.paths, split_seed_k)
            except ValueError as exc:
                notes.append(f"{task} split {split_name}: skipped ({exc})")
                continue
            ev = build_eval_set(ds, task, split, cfg, opts.quick_samples if opts.quick else None)
            limit = None if opts.quick else opts.safety_samples
            log(f"{task} {split_name} (seed {split_seed_k}): {len(ev)} of {len(split.test)} test samples, models {', '.join(mids) or 'none'}")
            methods: dict[str, dict] = {}
            for mid in mids:
                card = manifest[mid]
                check = {}
                sizes = card.get("training", {}).get("sizes")
                if sizes and sizes != split.sizes() and not fresh:
                    check["split_mismatch"] = f"card records {sizes}, this dataset gives {split.sizes()}"
                    notes.append(f"{mid}: split sizes differ from its card ({check['split_mismatch']})")
                gv = card.get("training", {}).get("generator_version")
                if gv is not None and ds.info.get("generator_version") not in (None, gv):
                    notes.append(f"{mid}: trained on generator {gv}, evaluated on {ds.info.get('generator_version')}")
                t0 = time.perf_counter()
                zm = load_model(mid, zoo_dir, threads=opts.threads)
                out = run_model(zm, ev, opts.chunk)
                methods[mid] = _method_result("model", out, ev, safety_config, limit, {"model": card.get("model"), **check})
                log(f"  {mid}: {time.perf_counter() - t0:.1f} s")
            base_fns = [("mean", lambda: run_mean(ev)), ("nearest", lambda: run_nearest(ev, encoder)),
                        ("classical", lambda: run_classical(ev)), ("stay", lambda: run_stay(ev)),
                        ("cell_mean", lambda: run_cell_mean(ev))]
            if task == "wpp":
                base_fns.append(("target_lookup", lambda: run_target_lookup(ev)))
            if task == "rtp" and any(e is not None for e in ev.true_extrinsics):
                base_fns.append(("classical_exact", lambda: run_classical_exact(ev)))
            base_fns.append(("classical_calib", lambda: run_classical_calibrated(ev, seed=split_seed_k)))
            for name, fn in base_fns:
                t0 = time.perf_counter()
                methods[f"baseline:{name}"] = _method_result("baseline", fn(), ev, safety_config, limit)
                log(f"  baseline {name}: {time.perf_counter() - t0:.1f} s")
            if safety_config is not None:  # what the safety stage makes of the demonstrations themselves
                demo = MethodOutput(ev.truth, trajectory_to_weights(ev.truth, cfg), np.ones(len(ev), bool), cfg,
                                    note="the ProMP reconstruction of each demonstration (ground truth)")
                methods["reference:demo"] = {"kind": "reference", "metrics": None, "n": int(len(ev)), "failed": 0, "failures": {},
                                             "note": demo.note, "safety": run_safety_stage(demo, ev, safety_config, limit)}
            floor = noise_floor(ds, ev, opts.floor_samples if not opts.quick else min(opts.floor_samples, 4))
            log(f"  noise floor: {floor.get('n', 0)} re-demonstrated scenes")
            ood = ood_gate(zoo_dir, manifest, mids, task, ev, methods, opts) if mids else {}
            evaluations.append({
                "task": task,
                "noise_floor": floor,
                "paired_tests": paired_claims(methods, task),
                "ood": ood,
                "shift": shift_domain(zoo_dir, data_root, manifest, mids, task, cfg, methods, opts, log) if not opts.quick else {},
                "dataset": str(ds.root),
                "dataset_info": {k: ds.info.get(k) for k in ("kind", "generator_version", "seed", "n_samples")},
                "split": split.to_dict(),
                "n_test_evaluated": int(len(ev)),
                "test_ids": ev.ids,
                "frames": ev.frame_note,
                "promp": cfg.to_dict(),
                "methods": methods,
            })
    return {
        "benchmark": "accuracy",
        "quick": opts.quick,
        "options": asdict(opts),
        "zoo": {"dir": str(zoo_dir), "evaluated": [m for t in chosen.values() for m in t], "missing": missing,
                "present": sorted(manifest)},
        "paper_source": PAPER_SOURCE,
        "paper": {"table1": PAPER_TABLE1, "table2": PAPER_TABLE2},
        "evaluations": evaluations,
        "seed_sweeps": {m: manifest[m].get("training", {}).get("seed_sweep") for t in chosen.values() for m in t
                        if manifest[m].get("training", {}).get("seed_sweep")},
        "notes": notes,
        "wall_s": round(time.perf_counter() - t_start, 1),
        "load_avg": {"start": [round(v, 2) for v in load_start], "end": [round(v, 2) for v in os.getloadavg()]},
    }
