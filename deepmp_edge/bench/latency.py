"""``bench latency``: how fast the edge runtime is on this CPU, against the targets and the floor.

Measured (batch 1, CPU, p50 / p99 of repeated calls after a warm-up):

- each zoo model through onnxruntime with 1 and 2 intra-op threads, against torch eager of the
  same weights in the same process (``export/bench_torch.py``, only when torch is installed);
- the model dynamically quantised to int8 (``onnxruntime.quantization.quantize_dynamic``), its
  latency and how much its outputs move on the golden test inputs;
- the safety stage alone with its per-stage split, the warm :meth:`Planner.plan` end to end,
  the cold ``deepmp-edge plan`` process (wall time and peak RSS from ``os.wait4``), and the
  import time of the runtime;
- the floor: each model's multiply-add FLOPs counted from the ONNX graph and the time a
  machine running at the measured numpy matmul rate would need for them.

Nothing here asserts on time: the numbers are printed and written.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.io.zoo import TASK_MODELS, load_golden, load_model
from deepmp_edge.bench.tables import markdown_table, zoo_cards

__all__ = [
    "TARGETS",
    "LatencyOptions",
    "percentiles",
    "time_calls",
    "count_flops",
    "run_latency",
    "latency_markdown",
    "demo_frame",
]

Log = Callable[[str], None]

#: The issue's targets, printed beside the measurements.
TARGETS = {
    "ort_vs_torch_speedup_cnn": 3.0,  # onnxruntime at least 3x faster than torch eager, batch 1, CNN models
    "warm_plan_p50_ms": 50.0,  # warm Planner.plan including safety
    "cold_plan_s": 3.0,  # cold `deepmp-edge plan` process
    "peak_rss_mb": 400.0,  # runtime peak RSS
}
CNN_MODELS = ("cnn", "cnn_residual", "ddmp")


@dataclass(frozen=True)
class LatencyOptions:
    """What ``bench latency`` measures.

    Attributes
    ----------
    quick : bool
        CI mode: fewer repetitions, at most ``quick_models`` models, one cold run.
    torch : bool or None
        Compare with torch eager (None: when torch is installed).
    checkpoint_dir : path or None
        Torch checkpoints of the zoo (default ``export.zoo_build.CHECKPOINT_DIR``).
    """

    quick: bool = False
    runs: int = 200
    warmup: int = 10
    threads: tuple[int, ...] = (1, 2)
    plan_runs: int = 30
    cold_runs: int = 3
    quick_models: int = 2
    torch: bool | None = None
    int8: bool = True
    checkpoint_dir: str | None = None

    def effective(self) -> "LatencyOptions":
        if not self.quick:
            return self
        from dataclasses import replace

        return replace(self, runs=min(self.runs, 20), warmup=min(self.warmup, 3), plan_runs=min(self.plan_runs, 3), cold_runs=1)


def percentiles(seconds: list[float] | np.ndarray) -> dict:
    """p50, p99 and mean in milliseconds of call durations given in seconds."""
    t = np.asarray(seconds, dtype=float) * 1e3
    if t.size == 0:
        return {"p50_ms": None, "p99_ms": None, "mean_ms": None, "n": 0}
    return {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "mean_ms": float(t.mean()), "n": int(t.size)}


def time_calls(fn: Callable[[], object], runs: int, warmup: int) -> list[float]:
    """Durations (s) of ``runs`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


# ------------------------------------------------------------------------------------------
# FLOPs


def _dims(t) -> tuple:
    return tuple(d.dim_value if d.HasField("dim_value") else None for d in t.type.tensor_type.shape.dim)


def count_flops(onnx_path: str | Path, batch: int = 1) -> dict:
    """Multiply-add FLOPs (2 per MAC) of Conv, ConvTranspose, Gemm and MatMul nodes at ``batch``.

    Shapes come from ``onnx.shape_inference`` after fixing every symbolic input dimension to
    ``batch``; element-wise ops, pooling and reductions are not counted (a few percent here).

    Returns
    -------
    dict with ``flops`` (int), ``by_op`` {op: flops}, ``parameters`` (initializer elements),
    ``uncounted`` (nodes of those types whose shapes could not be inferred)
    """
    import onnx

    model = onnx.load(str(onnx_path))
    for inp in model.graph.input:
        for d in inp.type.tensor_type.shape.dim:
            if not d.HasField("dim_value"):
                d.dim_value = int(batch)
    inf = onnx.shape_inference.infer_shapes(model)
    shapes = {}
    for vi in [*inf.graph.input, *inf.graph.value_info, *inf.graph.output]:
        shapes[vi.name] = _dims(vi)
    for init in inf.graph.initializer:
        shapes[init.name] = tuple(init.dims)
    by_op: dict[str, int] = {}
    uncounted = 0

    def known(*names: str) -> bool:
        return all(n in shapes and None not in shapes[n] for n in names)

    for node in inf.graph.node:
        op = node.op_type
        if op not in ("Conv", "ConvTranspose", "Gemm", "MatMul"):
            continue
        if not known(node.input[0], node.input[1], node.output[0]):
            uncounted += 1
            continue
        a, b, y = shapes[node.input[0]], shapes[node.input[1]], shapes[node.output[0]]
        attrs = {at.name: onnx.helper.get_attribute_value(at) for at in node.attribute}
        if op == "Conv":
            macs = int(np.prod(y)) * int(np.prod(b[1:]))  # out elements x (Cin/g * kh * kw)
        elif op == "ConvTranspose":
            macs = int(np.prod(a)) * int(b[1]) * int(np.prod(b[2:]))
        elif op == "Gemm":
            k = a[0] if attrs.get("transA", 0) else a[1]
            macs = int(np.prod(y)) * int(k)
        else:
            k = a[-1]
            macs = int(np.prod(y)) * int(k)
        by_op[op] = by_op.get(op, 0) + 2 * macs
    params = int(sum(int(np.prod(i.dims)) for i in inf.graph.initializer))
    return {"flops": int(sum(by_op.values())), "by_op": by_op, "parameters": params, "uncounted": uncounted}


# ------------------------------------------------------------------------------------------
# helpers


def demo_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One rendered home RGB-D frame with a phantom at the centre of region A (yaw 0.3 rad)."""
    from deepmp_edge.sim.render import render_scene
    from deepmp_edge.sim.phantom import Phantom

    return render_scene(Phantom(0.425, -0.03, 0.3), np.random.default_rng(seed))


def _feeds(model_id: str, card: dict, zoo_dir: Path) -> dict[str, np.ndarray]:
    inputs, _ = load_golden(card, zoo_dir)
    return {k: np.ascontiguousarray(v[:1], dtype=np.float32) for k, v in inputs.items()}


def _session(path: str | Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def _int8(model_id: str, card: dict, zoo_dir: Path, feeds: dict, threads: int, opts: LatencyOptions, tmp: Path) -> dict:
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
    except ImportError as exc:
        return {"error": f"onnxruntime.quantization unavailable ({exc})"}
    from deepmp_edge.core.metrics import end_distances_mm

    dst = tmp / f"{model_id}.int8.onnx"
    try:
        quantize_dynamic(str(Path(zoo_dir) / card["file"]), str(dst), weight_type=QuantType.QInt8)
        sess = _session(dst, threads)
    except Exception as exc:  # quantisation raises many types for unsupported graphs
        return {"error": f"quantize_dynamic failed: {type(exc).__name__}: {str(exc)[:200]}"}
    ref = _session(Path(zoo_dir) / card["file"], threads)
    golden, _ = load_golden(card, zoo_dir)
    gfeed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in golden.items()}
    names = [o.name for o in ref.get_outputs()]
    a = dict(zip(names, ref.run(names, gfeed)))
    b = dict(zip(names, sess.run(names, gfeed)))
    d_traj = float(np.max(np.abs(a["trajectory"].astype(float) - b["trajectory"])))
    d_ed = end_distances_mm(b["trajectory"].astype(float), a["trajectory"].astype(float))
    t = time_calls(lambda: sess.run(None, feeds), opts.runs, opts.warmup)
    return {
        "threads": threads,
        **percentiles(t),
        "size_bytes": dst.stat().st_size,
        "n_inputs_compared": int(len(next(iter(gfeed.values())))),
        "max_abs_trajectory_rad": d_traj,
        "max_contact_shift_mm": float(np.max(d_ed)),
        "max_abs_ood_score": float(np.max(np.abs(a["ood_score"] - b["ood_score"]))),
    }


#: A forked child's ru_maxrss starts at its parent's RSS (hundreds of MB once torch is loaded in
#: this process), so the command is started from a small launcher whose own child it is.
_LAUNCHER = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:])\n"
    "_, status, ru = os.wait4(p.pid, 0)\n"
    "sys.stderr.write(f'\\n__maxrss_kb__ {ru.ru_maxrss}\\n')\n"
    "sys.exit(os.waitstatus_to_exitcode(status))\n"
)


def _run_wait4(cmd: list[str], env: dict | None = None) -> dict:
    """Run ``cmd``; wall time, exit code, peak RSS in MB (the command's process alone)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], stdout=out, stderr=err, env=env)
        wall = time.perf_counter() - t0
        err.seek(0)
        lines = err.read().decode(errors="replace").strip().splitlines()
    rss = [ln for ln in lines if ln.startswith("__maxrss_kb__ ")]
    peak = float(rss[-1].split()[1]) / 1024.0 if rss else float("nan")
    tail = [ln for ln in lines if not ln.startswith("__maxrss_kb__ ") and ln.strip()][-1:] or [""]
    return {"wall_s": wall, "rc": proc.returncode, "peak_rss_mb": peak, "stderr_tail": tail[0][:300]}


def _cli() -> list[str]:
    exe = Path(sys.executable).with_name("deepmp-edge")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "deepmp_edge.cli"]


def import_time(modules: str = "deepmp_edge.planning.planner, safety, onnxruntime") -> dict:
    """Import time of the runtime: ``python -X importtime`` cumulative per top-level module, and
    the process wall time against a bare interpreter."""
    code = f"import {modules}"
    bare = min(_run_wait4([sys.executable, "-c", "pass"])["wall_s"] for _ in range(3))
    walls = [_run_wait4([sys.executable, "-c", code])["wall_s"] for _ in range(3)]
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True)
    top: dict[str, float] = {}
    pat = re.compile(r"import time:\s+(\d+)\s+\|\s+(\d+)\s+\|( *)(\S+)")
    for line in proc.stderr.splitlines():
        m = pat.match(line)
        if m and len(m.group(3)) == 1:  # top-level imports (one space of indentation)
            top[m.group(4)] = int(m.group(2)) / 1e6
    wanted = {k: v for k, v in top.items() if k.split(".")[0] in {s.strip().split(".")[0] for s in modules.split(",")} or v > 0.05}
    return {
        "modules": modules,
        "process_wall_s": float(np.median(walls)),
        "bare_python_s": bare,
        "import_s": float(np.median(walls)) - bare,
        "importtime_cumulative_s": dict(sorted(wanted.items(), key=lambda kv: -kv[1])[:8]),
    }


# ------------------------------------------------------------------------------------------
# driver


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
    tmp = Path(tempfile.mkdtemp(prefix="deepmp-bench-"))
    try:
        for mid in chosen:
            card = manifest[mid]
            log(f"model {mid}")
            feeds = _feeds(mid, card, zoo_dir)
            res: dict = {"model": card.get("model"), "task": card.get("task"), "inputs": {k: list(v.shape) for k, v in feeds.items()}}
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
            for th in opts.threads:
                zm = load_model(mid, zoo_dir, threads=th)
                sess = zm.session
                res["ort"][str(th)] = percentiles(time_calls(lambda: sess.run(None, feeds), opts.runs, opts.warmup))
                if tmod is not None:
                    res["torch"][str(th)] = {**percentiles(bt.time_eager(tmod, feeds, th, opts.runs, opts.warmup))}
                    res["torch"][str(th)]["speedup_ort"] = res["torch"][str(th)]["p50_ms"] / res["ort"][str(th)]["p50_ms"]
            if tmod is not None:
                ort_out = dict(zip(zm.output_names, zm.session.run(None, feeds)))
                res["torch_max_abs_vs_ort"] = bt.max_abs_difference(tmod, feeds, ort_out)
            if peak_gflops and res["flops"]:
                cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
                # the peak was measured on all usable cores: a thread count gets its share of it
                res["floor_ms"] = {str(th): res["flops"]["flops"] / (peak_gflops * 1e9 * min(th, cores) / cores) * 1e3 for th in opts.threads}
            if opts.int8:
                res["int8"] = _int8(mid, card, zoo_dir, feeds, 1, opts, tmp)
            models[mid] = res
        default = "cnn_residual" if "cnn_residual-rtp" in manifest else next((m.rsplit("-", 1)[0] for m in chosen if m.endswith("-rtp")), None)
        pipeline = _pipeline(zoo_dir, default, manifest, opts, tmp, log, notes) if default else {}
        if not default:
            notes.append("planning: no RTP model in the zoo, warm/cold plan not measured")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log("import time")
    imports = import_time()
    return {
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


def _pipeline(zoo_dir: Path, model: str, manifest: dict, opts: LatencyOptions, tmp: Path, log: Log, notes: list) -> dict:
    """Safety stage alone, warm Planner.plan, cold ``deepmp-edge plan``."""
    import cv2

    from deepmp_edge import safety

    from deepmp_edge.core.camera import D435I, camera_extrinsics
    from deepmp_edge.planning.planner import Planner
    from deepmp_edge.core.robot import HOME

    rgb, depth = demo_frame()
    out: dict = {"plan_model": model, "frame": "rendered home frame, phantom at the centre of region A (deepmp_edge.sim.render_scene, seed 0)"}
    # safety stage alone, on the model's output for this frame
    log("safety stage")
    planner = Planner(model=model, zoo_dir=zoo_dir, threads=1)
    t0 = time.perf_counter()
    scene = safety.scene_from_depth(depth, D435I, camera_extrinsics())
    out["scene_from_depth_ms"] = (time.perf_counter() - t0) * 1e3
    cfg_safety = safety.SafetyConfig.load()
    inputs = []
    try:
        plan = planner.plan(rgb, depth, "rtp", scene=scene)
        inputs.append(("the model's plan for the frame", plan.weights, plan.weight_cov, plan.promp))
    except Exception as exc:  # refused or crashed: time the stage on the classical baseline instead
        notes.append(f"safety stage alone: the {model} plan of the rendered frame failed ({type(exc).__name__}: {str(exc)[:160]}); "
                     "timed on the classical baseline's trajectory instead")
        from deepmp_edge.core.promp import ProMPConfig
        from deepmp_edge.bench.baselines import ClassicalFailure, classical_rtp

        pcfg = ProMPConfig.from_dict(manifest[f"{model}-rtp"]["promp"])
        try:
            traj, _ = classical_rtp(rgb, depth, D435I, camera_extrinsics(), pcfg)
            inputs.append(("the classical baseline's trajectory (ridge-fitted)", traj, None, pcfg))
        except ClassicalFailure as exc2:
            notes.append(f"safety stage alone: classical baseline failed too ({exc2})")
    out["safety"] = {"error": "no input the safety stage accepts"}
    for what, x, cov, pcfg in inputs:
        stages: dict[str, list] = {}

        def once() -> None:
            p = safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov)
            for k, v in p.report.durations.items():
                stages.setdefault(k, []).append(v / 1e3)

        try:
            once()
        except Exception as exc:
            out["safety"] = {"error": f"{what} is refused: {type(exc).__name__}: {str(exc)[:160]}"}
            continue
        n_plan = len(safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov).t)
        stages.clear()
        t = time_calls(once, opts.plan_runs * 2, 1)
        stages = {k: percentiles(v[-len(t):]) for k, v in stages.items()}
        out["safety"] = {**percentiles(t), "stages": stages, "samples_1khz": int(n_plan), "input": what}
        break
    # warm plan end to end
    out["warm_plan"] = {}
    for th in opts.threads:
        log(f"warm plan, {th} thread(s)")
        p = Planner(model=model, zoo_dir=zoo_dir, threads=th)
        for task, kw in (("rtp", {}), ("wpp", {"path": 1})):
            if f"{model}-{task}" not in manifest:
                continue
            try:
                t = time_calls(lambda: p.plan(rgb, depth, task, **kw), opts.plan_runs, 2)
                out["warm_plan"][f"{task}/{th}"] = percentiles(t)
            except Exception as exc:  # refused (OOD, unsafe) or crashed: recorded, not hidden
                t0 = time.perf_counter()
                try:
                    p.plan(rgb, depth, task, **kw)
                except Exception:
                    pass
                out["warm_plan"][f"{task}/{th}"] = {"error": f"{type(exc).__name__}: {str(exc)[:160]}",
                                                    "refused_after_ms": (time.perf_counter() - t0) * 1e3}
    # cold process
    log("cold plan")
    img_path, dep_path = tmp / "frame.png", tmp / "frame.npy"
    cv2.imwrite(str(img_path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(dep_path, depth)
    cmd = [*_cli(), "plan", str(img_path), str(dep_path), "--model", model, "--task", "rtp", "--out", str(tmp / "plan.json"), "--zoo", str(zoo_dir)]
    runs = [_run_wait4(cmd) for _ in range(opts.cold_runs)]
    out["cold_plan"] = {
        "command": "deepmp-edge plan frame.png frame.npy --model " + model + " --task rtp",
        "wall_s": float(np.median([r["wall_s"] for r in runs])),
        "wall_s_all": [r["wall_s"] for r in runs],
        "peak_rss_mb": float(max(r["peak_rss_mb"] for r in runs)),
        "exit_codes": [r["rc"] for r in runs],
        "stderr_tail": runs[-1]["stderr_tail"],
    }
    return out


# ------------------------------------------------------------------------------------------
# Markdown


def _ms(d: dict | None, key: str = "p50_ms") -> float | None:
    return None if not d else d.get(key)


def latency_markdown(res: dict, machine: dict | None = None) -> str:
    """The results as Markdown, with the targets beside the numbers."""
    tg = res["targets"]
    lines = ["# Latency benchmark" + (" (quick)" if res["quick"] else ""), ""]
    if machine:
        lines.append(f"Machine: {machine['cpu']}, {machine['usable_cores']} usable of {machine['logical_cores']} logical cores, "
                     f"{machine.get('memory_gib')} GiB; Python {machine['python']}, onnxruntime {machine['packages'].get('onnxruntime')}, "
                     f"torch {machine['packages'].get('torch')}, numpy float32 matmul peak {machine.get('matmul_gflops')} GFLOP/s "
                     f"(all usable cores; the floor assumes that peak for {max(res['options']['threads'])} threads and its share per thread).")
        lines.append("")
    z = res["zoo"]
    lines.append(f"Batch 1, p50 / p99 over {res['options']['runs'] if not res['quick'] else min(res['options']['runs'], 20)} runs after a warm-up. "
                 f"Models measured: {', '.join(z['measured']) or 'none'}; missing from the zoo: {', '.join(z['missing']) or 'none'}.")
    lines.append("")
    lines.append("## Models: onnxruntime vs torch eager (same weights, same process)")
    lines.append("")
    headers = ["model", "threads", "ORT p50 ms", "ORT p99 ms", "torch p50 ms", "torch p99 ms", "speedup (torch/ORT)",
               "target", "MFLOP", "floor ms", "ORT / floor"]
    rows = []
    for mid, r in res["models"].items():
        mflop = r["flops"]["flops"] / 1e6 if r.get("flops") else None
        for th, o in r["ort"].items():
            tr = r["torch"].get(th)
            floor = (r.get("floor_ms") or {}).get(th)
            target = f">= {tg['ort_vs_torch_speedup_cnn']:g}x" if r.get("model") in CNN_MODELS else "-"
            rows.append([mid, int(th), o["p50_ms"], o["p99_ms"], _ms(tr), _ms(tr, "p99_ms"), tr.get("speedup_ort") if tr else None,
                         target, mflop, floor, (o["p50_ms"] / floor) if floor else None])
    lines.append(markdown_table(headers, rows))
    lines.append("")
    srcs = [f"{m}: {r['torch_source']}" + (f" (max |torch - ORT| {r['torch_max_abs_vs_ort']:.1e})" if r.get("torch_max_abs_vs_ort") is not None else "")
            for m, r in res["models"].items() if r.get("torch_source")]
    if srcs:
        lines += ["Torch weights: " + "; ".join(srcs) + ".", ""]
    lines.append("## int8 dynamic quantisation (1 thread)")
    lines.append("")
    rows = []
    for mid, r in res["models"].items():
        q = r.get("int8")
        if not q:
            continue
        if "error" in q:
            rows.append([mid, None, None, None, None, None, q["error"]])
        else:
            rows.append([mid, r["ort"].get("1", {}).get("p50_ms"), q["p50_ms"], q["p99_ms"], q["max_abs_trajectory_rad"], q["max_contact_shift_mm"],
                         f"{q['n_inputs_compared']} golden test inputs, {q['size_bytes'] / 1e3:.0f} kB"])
    lines.append(markdown_table(["model", "fp32 p50 ms", "int8 p50 ms", "int8 p99 ms", "max |dq| rad", "max contact shift mm", "note"], rows))
    lines.append("")
    lines.append(f"## Pipeline (model `{res.get('plan_model')}`)")
    lines.append("")
    rows = []
    s = res.get("safety")
    if s and "error" not in s:
        rows.append(["safety stage alone (make_safe)", s["p50_ms"], s["p99_ms"], "-", f"{s['samples_1khz']} samples at 1 kHz"])
        for k, v in s["stages"].items():
            rows.append([f"  stage {k}", v["p50_ms"], v["p99_ms"], "-", ""])
    elif s:
        rows.append(["safety stage alone", None, None, "-", s["error"]])
    if "scene_from_depth_ms" in res:
        rows.append(["scene from depth", res["scene_from_depth_ms"], None, "-", "once per frame"])
    for k, v in (res.get("warm_plan") or {}).items():
        task, th = k.split("/")
        target = f"< {tg['warm_plan_p50_ms']:g} ms p50" if task == "rtp" else "-"
        rows.append([f"warm Planner.plan {task}, {th} thread(s)", v.get("p50_ms"), v.get("p99_ms"), target, v.get("error", "")])
    c = res.get("cold_plan")
    if c:
        rows.append(["cold `deepmp-edge plan` wall", c["wall_s"] * 1e3, max(c["wall_s_all"]) * 1e3, f"< {tg['cold_plan_s']:g} s",
                     f"exit codes {c['exit_codes']}"])
        rows.append(["cold plan peak RSS (MB)", c["peak_rss_mb"], None, f"< {tg['peak_rss_mb']:g} MB", "os.wait4 ru_maxrss of the child"])
    im = res.get("imports")
    if im:
        rows.append([f"import {im['modules']}", im["import_s"] * 1e3, None, "-",
                     "; ".join(f"{k} {v * 1e3:.0f} ms" for k, v in im["importtime_cumulative_s"].items())])
    lines.append(markdown_table(["what", "p50 ms", "p99 ms", "target", "note"], rows))
    lines.append("")
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    return "\n".join(lines)
