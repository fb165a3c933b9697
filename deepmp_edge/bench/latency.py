"""``bench latency``: how fast the edge runtime is on this CPU, against the targets and the floor.

Measured (batch 1, CPU, p50 / p99 of repeated calls after a warm-up):

- each zoo model through onnxruntime with 1 and 2 intra-op threads, against torch eager of the
  same weights in the same process (``export/bench_torch.py``, only when torch is installed),
  the two called alternately (the speedup is torch p50 over the alternated ORT calls' p50);
- the zoo's tuned session (its options on the card's runtime graph, :mod:`deepmp_edge.io.zoo_runtime`)
  beside the previous one (the model file, optimisation ALL and thread counts only; calls
  alternated, same run), and each session option changed alone against it, wall and CPU time
  (:mod:`deepmp_edge.bench.ort_options`), with the session creation time;
- the model dynamically quantised to int8 (``onnxruntime.quantization.quantize_dynamic``), its
  latency and how much its outputs move on the golden test inputs; and statically quantised
  (QDQ, calibrated on training frames ``data/rtp-rgbd``, or fresh frames of the training domain
  from :mod:`deepmp_edge.sim` where it is missing), beside fp32 in the same run, with the contact
  point's shift on held-out frames (``data/heldout/rtp-rgbd``);
- the safety stage's internals beside the implementations they replace (sphere tier vs the box
  filter, batched vs pinocchio forward kinematics and Jacobians, cached vs rebuilt basis);
- the safety stage alone with its per-stage split, the warm :meth:`Planner.plan` end to end,
  the cold ``deepmp-edge plan`` process (wall time and peak RSS from ``os.wait4``), and the
  import time of the runtime;
- the floor: each model's multiply-add FLOPs counted from the ONNX graph and the time a
  machine running at the measured numpy matmul rate would need for them; and the same FLOPs at
  the rate of an onnxruntime SGEMM timed in calls alternated with the model's (same threads,
  same load: the ratio that stays meaningful on a shared machine).

Every figure is printed beside its anchor (target, floor, torch, previous implementation) with
p50 and its spread (p90/p99). Nothing here asserts on time: the numbers are printed and written.
On a machine shared with other work the absolute numbers are noisy; the pairs timed with
alternating calls (:func:`time_pair`) stay comparable.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.bench.flops import count_flops, same_load_floor
from deepmp_edge.bench.latency_options import TARGETS, LatencyOptions
from deepmp_edge.bench.ort_options import option_sweep, session_creation
from deepmp_edge.bench.plan_latency import pipeline_latency
from deepmp_edge.bench.quantize import calibration_frames, dynamic_int8, ort_session, static_int8
from deepmp_edge.bench.tables import zoo_cards
from deepmp_edge.bench.timing import import_time, percentiles, time_pair
from deepmp_edge.io.zoo import TASK_MODELS, load_golden, load_model

__all__ = ["run_latency"]

Log = Callable[[str], None]
#: Alternated ORT/torch pairs timed with more than one thread (all ``runs`` with one thread).
TORCH_MULTI_THREAD_RUNS = 40


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _feeds(model_id: str, card: dict, zoo_dir: Path) -> dict[str, np.ndarray]:
    inputs, _ = load_golden(card, zoo_dir)
    return {k: np.ascontiguousarray(v[:1], dtype=np.float32) for k, v in inputs.items()}


def _choose(manifest: dict, opts: LatencyOptions) -> tuple[list[str], list[str]]:
    ids = [f"{m}-{t}" for t, names in TASK_MODELS.items() for m in names]
    have = [m for m in ids if m in manifest]
    missing = [m for m in ids if m not in manifest]
    if opts.quick:
        rtp = [m for m in have if m.endswith("-rtp")][:1]
        wpp = [m for m in have if m.endswith("-wpp")][:1]
        have = (rtp + wpp + [m for m in have if m not in rtp + wpp])[: opts.quick_models]
    return have, missing


def _torch_side(opts: LatencyOptions, log: Log):
    if opts.torch is False:
        return None, "not requested (--no-torch)"
    try:
        import deepmp_edge.export.bench_torch as bt  # the only torch import path of the benchmarks
    except ImportError as exc:
        if opts.torch:
            raise
        return None, f"torch not installed ({exc})"
    return bt, None


def run_latency(zoo_dir: Path, opts: LatencyOptions = LatencyOptions(), log: Log = lambda s: None, peak_gflops: float | None = None) -> dict:
    """Measure everything listed in the module docstring; return JSON-able results."""
    t_start = time.perf_counter()
    opts = opts.effective()
    notes: list[str] = []
    manifest = zoo_cards(zoo_dir, notes)
    chosen, missing = _choose(manifest, opts)
    bt, torch_note = _torch_side(opts, log)
    if torch_note:
        notes.append(f"torch eager: {torch_note}")
    models: dict[str, dict] = {}
    sessions: dict = {}
    calib = held = frames_source = None
    load_start, cpu_start = _loadavg(), time.process_time()
    tmp = Path(tempfile.mkdtemp(prefix="deepmp-bench-"))
    try:
        for mid in chosen:
            card = manifest[mid]
            log(f"model {mid}")
            feeds = _feeds(mid, card, zoo_dir)
            res: dict = {"model": card.get("model"), "task": card.get("task"), "inputs": {k: list(v.shape) for k, v in feeds.items()},
                         "loadavg": _loadavg()}
            try:
                res["flops"] = count_flops(Path(zoo_dir) / card["file"])
            except ImportError:
                res["flops"] = None
                notes.append("FLOPs: the onnx package is not installed")
            res["ort"], res["torch"] = {}, {}
            tmod = None
            if bt is not None:
                try:
                    tmod, src = bt.torch_module(mid, card, zoo_dir, opts.checkpoint_dir)
                    res["torch_source"] = src
                except Exception as exc:  # a checkpoint that does not fit: report, keep going
                    res["torch_source"] = f"unavailable: {type(exc).__name__}: {str(exc)[:200]}"
            res["ort_previous_options"] = {}
            for th in opts.threads:
                zm = load_model(mid, zoo_dir, threads=th)
                sess = zm.session
                res["ort_graph"] = zm.path.name
                prev = ort_session(Path(zoo_dir) / card["file"], th, tuned=False)
                t_new, t_old = time_pair(lambda: sess.run(None, feeds), lambda: prev.run(None, feeds), opts.runs, opts.warmup)
                res["ort"][str(th)] = percentiles(t_new)
                res["ort_previous_options"][str(th)] = percentiles(t_old)
                if tmod is not None:
                    try:
                        # alternated with the tuned ORT session, call by call (same machine load)
                        bt.time_eager(tmod, feeds, th, 0, opts.warmup)
                        t_torch, t_alt = [], []
                        # with 2 threads on a loaded machine a torch call can take ~1 s (its OpenMP
                        # barrier under contention): fewer pairs there keep the run inside its budget
                        for _ in range(opts.runs if th == 1 else min(opts.runs, TORCH_MULTI_THREAD_RUNS)):
                            t0 = time.perf_counter()
                            sess.run(None, feeds)
                            t_alt.append(time.perf_counter() - t0)
                            t_torch.append(bt.time_eager(tmod, feeds, th, 1, 0)[0])
                    except Exception as exc:  # a checkpoint whose inputs differ from the zoo's: report, keep going
                        res["torch_source"] = f"unavailable: {type(exc).__name__}: {str(exc)[:200]}"
                        tmod, res["torch"] = None, {}
                        continue
                    res["torch"][str(th)] = {**percentiles(t_torch)}
                    res["torch"][str(th)]["ort_alternated"] = percentiles(t_alt)
                    res["torch"][str(th)]["speedup_ort"] = res["torch"][str(th)]["p50_ms"] / res["torch"][str(th)]["ort_alternated"]["p50_ms"]
            if tmod is not None:
                ort_out = dict(zip(zm.output_names, zm.session.run(None, feeds)))
                res["torch_max_abs_vs_ort"] = bt.max_abs_difference(tmod, feeds, ort_out)
            if peak_gflops and res["flops"]:
                cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
                # the peak was measured on all usable cores: a thread count gets its share of it
                res["floor_ms"] = {str(th): res["flops"]["flops"] / (peak_gflops * 1e9 * min(th, cores) / cores) * 1e3 for th in opts.threads}
            if res.get("flops"):
                res["floor_same_load"] = {}
                for th in opts.threads:
                    zm = load_model(mid, zoo_dir, threads=th)
                    res["floor_same_load"][str(th)] = same_load_floor(lambda: zm.session.run(None, feeds), res["flops"]["flops"], th,
                                                                      max(opts.runs // 2, 5), opts.warmup)
            if opts.int8:
                res["int8"] = dynamic_int8(mid, card, zoo_dir, feeds, 1, opts.runs, opts.warmup, tmp)
            if opts.int8_static and card.get("task") == "rtp" and [i["name"] for i in card["inputs"]] == ["image"]:
                if calib is None:
                    log(f"static int8: {opts.calib_frames} calibration and {opts.held_frames} held-out frames")
                    c = calibration_frames(opts.calib_frames, 11, tmp, dataset_dir=Path(opts.calib_dir) if opts.calib_dir else None)
                    h = calibration_frames(opts.held_frames, 12, tmp, dataset_dir=Path(opts.held_dir) if opts.held_dir else None)
                    calib, held = c["image"], h["image"]
                    frames_source = {"calibration": c["source"], "held_out": h["source"]}
                    del c, h
                log(f"static int8 {mid}")
                res["int8_static"] = static_int8(mid, card, zoo_dir, 1, opts.runs, opts.warmup, tmp, calib, held)
                res["int8_static"]["frames"] = frames_source
            models[mid] = res
        default = "cnn_residual" if "cnn_residual-rtp" in manifest else next((m.rsplit("-", 1)[0] for m in chosen if m.endswith("-rtp")), None)
        if opts.option_sweep and default and f"{default}-rtp" in chosen:
            mid = f"{default}-rtp"
            log(f"session options, one at a time ({mid})")
            feeds = _feeds(mid, manifest[mid], zoo_dir)
            sessions["model"] = mid
            sessions["creation"] = session_creation(mid, zoo_dir)
            sessions["sweeps"] = {str(th): option_sweep(mid, manifest[mid], zoo_dir, feeds, th, opts.option_runs, opts.warmup) for th in opts.threads}
        pipeline = pipeline_latency(zoo_dir, default, manifest, opts, tmp, log, notes) if default else {}
        if not default:
            notes.append("planning: no RTP model in the zoo, warm/cold plan not measured")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log("import time")
    imports = import_time()
    return {
        "machine_load": {"loadavg_start": load_start, "loadavg_end": _loadavg(), "cpu_s_this_process": round(time.process_time() - cpu_start, 1),
                         "note": "1/5/15-minute load averages of the shared 2-core machine (os.getloadavg)"},
        "sessions": sessions,
        "benchmark": "latency",
        "quick": opts.quick,
        "options": asdict(opts),
        "zoo": {"dir": str(zoo_dir), "measured": chosen, "missing": missing},
        "targets": TARGETS,
        "peak_gflops": peak_gflops,
        "models": models,
        **pipeline,
        "imports": imports,
        "notes": notes,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
