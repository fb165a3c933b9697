"""``bench latency``: how fast the edge runtime is on this CPU, against the targets and the floor.

Measured (batch 1, CPU, p50 / p99 of repeated calls after a warm-up):

- each zoo model through onnxruntime with 1 and 2 intra-op threads, against torch eager of the
  same weights in the same process (``export/bench_torch.py``, only when torch is installed);
- the zoo's tuned session options beside the previous ones (calls alternated, same run);
- the model dynamically quantised to int8 (``onnxruntime.quantization.quantize_dynamic``), its
  latency and how much its outputs move on the golden test inputs; and statically quantised
  (QDQ, calibrated on fresh frames of the training domain from :mod:`deepmp_edge.sim`), beside
  fp32 in the same run, with the contact point's shift on held-out frames;
- the safety stage's internals beside the implementations they replace (sphere tier vs the box
  filter, batched vs pinocchio forward kinematics and Jacobians, cached vs rebuilt basis);
- the safety stage alone with its per-stage split, the warm :meth:`Planner.plan` end to end,
  the cold ``deepmp-edge plan`` process (wall time and peak RSS from ``os.wait4``), and the
  import time of the runtime;
- the floor: each model's multiply-add FLOPs counted from the ONNX graph and the time a
  machine running at the measured numpy matmul rate would need for them.

Every figure is printed beside its anchor (target, floor, torch, previous implementation) with
p50 and its spread (p90/p99). Nothing here asserts on time: the numbers are printed and written.
On a machine shared with other work the absolute numbers are noisy; the pairs timed with
alternating calls (:func:`time_pair`) stay comparable.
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
    "TARGETS_12",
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
#: Issue 12's targets (2 cores, p50), printed beside what this run measured.
TARGETS_12 = {
    "safety_rtp_ms": 10.0,
    "scene_from_depth_ms": 5.0,
    "warm_plan_rtp_ms": 30.0,
    "warm_plan_wpp_ms": 60.0,
    "cold_plan_s": 1.5,
    "peak_rss_mb": 300.0,
    "ort_vs_torch": 3.0,
    "ort_vs_floor": 1.5,
    "int8_speedup": 1.5,
    "int8_contact_mm": 2.0,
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
    int8_static: bool = True
    calib_frames: int = 40
    held_frames: int = 24

    def effective(self) -> "LatencyOptions":
        if not self.quick:
            return self
        from dataclasses import replace

        return replace(self, runs=min(self.runs, 20), warmup=min(self.warmup, 3), plan_runs=min(self.plan_runs, 3), cold_runs=1,
                       int8_static=False)


def percentiles(seconds: list[float] | np.ndarray) -> dict:
    """p50, p90, p99 and mean in milliseconds of call durations given in seconds."""
    t = np.asarray(seconds, dtype=float) * 1e3
    if t.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "mean_ms": None, "n": 0}
    return {"p50_ms": float(np.percentile(t, 50)), "p90_ms": float(np.percentile(t, 90)), "p99_ms": float(np.percentile(t, 99)),
            "mean_ms": float(t.mean()), "n": int(t.size)}


def time_pair(a: Callable[[], object], b: Callable[[], object], runs: int, warmup: int) -> tuple[list[float], list[float]]:
    """Durations (s) of ``a`` and ``b`` called alternately (so both see the same machine load)."""
    for _ in range(warmup):
        a()
        b()
    ta, tb = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        a()
        t1 = time.perf_counter()
        b()
        ta.append(t1 - t0)
        tb.append(time.perf_counter() - t1)
    return ta, tb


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


def _session(path: str | Path, threads: int, tuned: bool = True):
    """A CPU session with the zoo's tuned options, or (``tuned=False``) the previous ones
    (optimisation ALL and thread counts only: the anchor the tuned options are printed beside)."""
    import onnxruntime as ort

    from deepmp_edge.io.zoo import session_options

    if tuned:
        opts = session_options(threads)
    else:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def calibration_frames(samples: int, seed: int, tmp: Path, with_depth: bool = False) -> dict:
    """Network images (B, 3, 256, 256) of a small fresh RTP-RGBD set from :mod:`deepmp_edge.sim`
    (its training domain): the calibration and held-out frames of the static int8 model."""
    from deepmp_edge.core.preprocess import image_tensor
    from deepmp_edge.core.promp import ProMPConfig
    from deepmp_edge.sim import generate
    from deepmp_edge.sim.layout import load_dataset

    root = generate("rtp-rgbd", Path(tmp) / f"rtp-{seed}-{samples}", seed=seed, samples=samples, workers=1)
    data = load_dataset(root, ProMPConfig.for_task("rtp"), load_depth=with_depth)
    return {"image": image_tensor(data.images), "dataset": data}


def quantize_static_qdq(src: str | Path, dst: str | Path, images: np.ndarray, exclude_last: bool = True,
                        reduce_range: bool = True, op_types: tuple | None = ("Conv", "Gemm"),
                        exclude_first_conv: bool = False) -> dict:
    """Static QDQ int8 (per-channel int8 weights, uint8 activations, min-max calibration on
    ``images`` (B, 3, 256, 256)) of an image-only model; Conv and Gemm quantised, the ProMP map
    (MatMul with the basis) and, with ``exclude_last``, the output Gemm kept in float."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter([{"image": images[i:i + 1].astype(np.float32)} for i in range(len(images))])

        def get_next(self):
            return next(self._it, None)

    pre = Path(dst).with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    nodes = onnx.load(str(pre)).graph.node
    gemms = [n.name for n in nodes if n.op_type == "Gemm"]
    convs = [n.name for n in nodes if n.op_type == "Conv"]
    exclude = ([n.name for n in nodes if n.op_type == "MatMul"] + (gemms[-1:] if exclude_last else [])
               + (convs[:1] if exclude_first_conv else []))
    quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    reduce_range=reduce_range,  # 7-bit weights: no u8s8 saturation on AVX2 without VNNI
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    op_types_to_quantize=list(op_types) if op_types else None, nodes_to_exclude=exclude)
    return {"calibration_frames": int(len(images)), "excluded": exclude, "size_bytes": Path(dst).stat().st_size}


def static_int8(model_id: str, card: dict, zoo_dir: Path, threads: int, opts: "LatencyOptions", tmp: Path,
                calib: np.ndarray, held: np.ndarray) -> dict:
    """Static QDQ int8 of one image-only model: latency beside fp32 (same options, same run) and
    how far the contact point moves (forward kinematics of the last trajectory sample) on
    held-out frames; ``default_ok`` says whether it meets the bar to become the default
    (contact moves <= 2 mm on every held-out frame and >= 1.5x faster at p50)."""
    from deepmp_edge.core.metrics import end_distances_mm

    if [i["name"] for i in card["inputs"]] != ["image"]:
        return {"error": "not an image-only model (static calibration set has images only)"}
    src = Path(zoo_dir) / card["file"]
    dst = tmp / f"{model_id}.qdq.onnx"
    try:
        info = quantize_static_qdq(src, dst, calib)
    except Exception as exc:  # quantisation raises many types for unsupported graphs
        return {"error": f"quantize_static failed: {type(exc).__name__}: {str(exc)[:200]}"}
    ref, q8 = _session(src, threads), _session(dst, threads)
    names = [o.name for o in ref.get_outputs()]
    a = dict(zip(names, ref.run(names, {"image": held.astype(np.float32)})))
    b = dict(zip(names, q8.run(names, {"image": held.astype(np.float32)})))
    shift = end_distances_mm(b["trajectory"].astype(float), a["trajectory"].astype(float))
    feed = {"image": np.ascontiguousarray(held[:1], dtype=np.float32)}
    t_fp, t_q = [], []
    for _ in range(opts.warmup):
        ref.run(None, feed)
        q8.run(None, feed)
    for _ in range(opts.runs):  # interleaved, so both see the same machine load
        t0 = time.perf_counter()
        ref.run(None, feed)
        t1 = time.perf_counter()
        q8.run(None, feed)
        t_fp.append(t1 - t0)
        t_q.append(time.perf_counter() - t1)
    fp, qq = percentiles(t_fp), percentiles(t_q)
    speedup = fp["p50_ms"] / qq["p50_ms"]
    return {
        **info, "threads": threads, "fp32": fp, "int8": qq, "speedup": speedup,
        "held_out_frames": int(len(held)),
        "contact_shift_mm": {"p50": float(np.median(shift)), "p90": float(np.percentile(shift, 90)), "max": float(shift.max())},
        "max_abs_trajectory_rad": float(np.max(np.abs(a["trajectory"].astype(float) - b["trajectory"]))),
        "max_abs_ood_score": float(np.max(np.abs(a["ood_score"] - b["ood_score"]))),
        "default_ok": bool(shift.max() <= 2.0 and speedup >= 1.5),
    }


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
    calib = held = None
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
            res["ort_previous_options"] = {}
            for th in opts.threads:
                zm = load_model(mid, zoo_dir, threads=th)
                sess = zm.session
                prev = _session(Path(zoo_dir) / card["file"], th, tuned=False)
                t_new, t_old = time_pair(lambda: sess.run(None, feeds), lambda: prev.run(None, feeds), opts.runs, opts.warmup)
                res["ort"][str(th)] = percentiles(t_new)
                res["ort_previous_options"][str(th)] = percentiles(t_old)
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
            if opts.int8_static and card.get("task") == "rtp" and [i["name"] for i in card["inputs"]] == ["image"]:
                if calib is None:
                    log(f"static int8: generating {opts.calib_frames} calibration and {opts.held_frames} held-out frames")
                    calib = calibration_frames(opts.calib_frames, 11, tmp)["image"]
                    held = calibration_frames(opts.held_frames, 12, tmp)["image"]
                log(f"static int8 {mid}")
                res["int8_static"] = static_int8(mid, card, zoo_dir, 1, opts, tmp, calib, held)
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
    ext = camera_extrinsics()
    out["scene_from_depth"] = percentiles(time_calls(lambda: safety.scene_from_depth(depth, D435I, ext), opts.plan_runs, 1))
    cfg_safety = safety.SafetyConfig.load()
    inputs = []
    try:
        plan = planner.plan(rgb, depth, "rtp")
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
        final = safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov)
        out["safety_internals"] = safety_internals(final.weights, pcfg, scene, cfg_safety, opts)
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


def _pinocchio_joint_poses(q: np.ndarray) -> np.ndarray:
    """The previous forward kinematics of stage 3: one pinocchio call per configuration."""
    import pinocchio as pin

    from deepmp_edge.core.robot import load_panda

    model = load_panda().model
    data = model.createData()
    out = np.empty((len(q), 8, 4, 4))
    out[:, 0] = np.eye(4)
    for k, qk in enumerate(q):
        pin.forwardKinematics(model, data, qk)
        for j in range(1, 8):
            out[k, j] = data.oMi[j].homogeneous
    return out


def _pinocchio_contact_speed(weights: np.ndarray, cfg, s: np.ndarray) -> np.ndarray:
    """The previous |dp/ds| of stage 4: a pinocchio frame Jacobian per phase."""
    import pinocchio as pin

    from deepmp_edge.core import promp
    from deepmp_edge.core.robot import load_panda

    panda = load_panda()
    model, data = panda.model, panda.model.createData()
    q = promp.weights_to_trajectory(weights, cfg, z=s)
    dq = promp.weights_to_trajectory(weights, cfg, z=s, order=1)
    out = np.empty(len(s))
    for i in range(len(s)):
        jac = pin.computeFrameJacobian(model, data, q[i], panda.contact_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        out[i] = np.linalg.norm(jac[:3] @ dq[i])
    return out


def safety_internals(weights: np.ndarray, cfg, scene, config, opts: LatencyOptions) -> dict:
    """Stage internals beside the implementation they replace, timed alternately in one run:
    stage 3 with the sphere tier vs the previous box filter (both ending in fcl), the batched
    forward kinematics vs a pinocchio call per pose, the batched contact-speed Jacobian vs
    pinocchio's per phase, the cached ProMP grid basis vs rebuilding it."""
    from deepmp_edge.core import promp
    from deepmp_edge.safety.collision import check_collisions
    from deepmp_edge.safety.report import SafetyReport
    from deepmp_edge.safety.retime import contact_speed_profile
    from deepmp_edge.safety.robot_geometry import joint_poses

    runs = max(5, opts.plan_runs)
    out: dict = {}
    reports = {}

    def stage3(tiers: str):
        def run():
            rep = SafetyReport("rtp", config.to_dict())
            reports[tiers] = (check_collisions(weights, cfg, scene, "rtp", config, rep, tiers=tiers), rep)
        return run

    a, b = time_pair(stage3("spheres"), stage3("boxes"), runs, 1)
    col, rep = reports["spheres"]
    same = [c.name for c in rep.checks] == [c.name for c in reports["boxes"][1].checks]
    out["collision"] = {"new": percentiles(a), "previous": percentiles(b), "check_poses": col.n_checks,
                        "tier_two": col.tier_two, "same_checks": same,
                        "new_label": "sphere tier + fcl where a bound comes within 2 mm",
                        "previous_label": "every vertex posed, box filter + fcl"}
    q = col.q
    a, b = time_pair(lambda: joint_poses(q), lambda: _pinocchio_joint_poses(q), runs, 1)
    out["forward_kinematics"] = {"new": percentiles(a), "previous": percentiles(b), "poses": int(len(q)),
                                 "new_label": "batched numpy", "previous_label": "pinocchio per pose"}
    grid = np.linspace(0.0, 1.0, config.retime_grid)
    a, b = time_pair(lambda: contact_speed_profile(weights, cfg, grid), lambda: _pinocchio_contact_speed(weights, cfg, grid), runs, 1)
    out["contact_speed"] = {"new": percentiles(a), "previous": percentiles(b), "phases": int(len(grid)),
                            "new_label": "batched Jacobian", "previous_label": "pinocchio Jacobian per phase"}
    z = promp.phase(cfg.n_samples)
    a, b = time_pair(lambda: promp.basis_on_grid(cfg, cfg.n_samples), lambda: promp.basis(z, cfg), runs * 10, 1)
    out["promp_basis"] = {"new": percentiles(a), "previous": percentiles(b), "samples": int(cfg.n_samples),
                          "new_label": "cached per (config, grid)", "previous_label": "rebuilt per call"}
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
    headers = ["model", "threads", "ORT p50 ms", "ORT p90 ms", "ORT p99 ms", "previous options p50 ms", "torch p50 ms", "torch p99 ms",
               "speedup (torch/ORT)", "target", "MFLOP", "floor ms", "ORT / floor"]
    rows = []
    for mid, r in res["models"].items():
        mflop = r["flops"]["flops"] / 1e6 if r.get("flops") else None
        for th, o in r["ort"].items():
            tr = r["torch"].get(th)
            floor = (r.get("floor_ms") or {}).get(th)
            target = f">= {tg['ort_vs_torch_speedup_cnn']:g}x" if r.get("model") in CNN_MODELS else "-"
            prev = (r.get("ort_previous_options") or {}).get(th)
            rows.append([mid, int(th), o["p50_ms"], o.get("p90_ms"), o["p99_ms"], _ms(prev), _ms(tr), _ms(tr, "p99_ms"),
                         tr.get("speedup_ort") if tr else None, target, mflop, floor, (o["p50_ms"] / floor) if floor else None])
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
    rows = []
    for mid, r in res["models"].items():
        q = r.get("int8_static")
        if not q:
            continue
        if "error" in q:
            rows.append([mid] + [None] * 7 + [q["error"]])
            continue
        sh = q["contact_shift_mm"]
        rows.append([mid, q["fp32"]["p50_ms"], q["fp32"]["p90_ms"], q["int8"]["p50_ms"], q["int8"]["p90_ms"], q["speedup"],
                     sh["p50"], sh["max"], f"{'default-worthy' if q['default_ok'] else 'not the default'} (bar: >= "
                     f"{TARGETS_12['int8_speedup']:g}x and <= {TARGETS_12['int8_contact_mm']:g} mm); {q['calibration_frames']} "
                     f"calibration / {q['held_out_frames']} held-out sim frames"])
    if rows:
        lines += ["## int8 static QDQ (calibrated on fresh training-domain frames) vs fp32, 1 thread, alternated calls", ""]
        lines.append(markdown_table(["model", "fp32 p50 ms", "fp32 p90 ms", "int8 p50 ms", "int8 p90 ms", "speedup",
                                     "contact shift p50 mm", "contact shift max mm", "verdict"], rows))
        lines.append("")
    lines.append(f"## Pipeline (model `{res.get('plan_model')}`)")
    lines.append("")
    rows = []
    s = res.get("safety")
    if s and "error" not in s:
        rows.append(["safety stage alone (make_safe)", s["p50_ms"], s["p99_ms"], f"<= {TARGETS_12['safety_rtp_ms']:g} ms (issue 12)",
                     f"{s['samples_1khz']} samples at 1 kHz; p90 {s.get('p90_ms', float('nan')):.1f} ms"])
        for k, v in s["stages"].items():
            rows.append([f"  stage {k}", v["p50_ms"], v["p99_ms"], "-", f"p90 {v.get('p90_ms', float('nan')):.2f} ms"])
    elif s:
        rows.append(["safety stage alone", None, None, "-", s["error"]])
    if res.get("scene_from_depth"):
        sd = res["scene_from_depth"]
        rows.append(["scene from depth", sd["p50_ms"], sd["p99_ms"], f"<= {TARGETS_12['scene_from_depth_ms']:g} ms (issue 12)",
                     f"once per frame; p90 {sd['p90_ms']:.1f} ms"])
    elif "scene_from_depth_ms" in res:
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
    si = res.get("safety_internals")
    if si:
        lines += ["## Safety stage internals: new beside the previous implementation (same run, calls alternated)", ""]
        rows = []
        for what, v in si.items():
            extra = {"collision": lambda v: f"{v['check_poses']} check poses; tier two got {v['tier_two']}; same checks: {v['same_checks']}",
                     "forward_kinematics": lambda v: f"{v['poses']} poses",
                     "contact_speed": lambda v: f"{v['phases']} phases",
                     "promp_basis": lambda v: f"{v['samples']} samples"}[what](v)
            rows.append([what, v["new_label"], v["new"]["p50_ms"], v["new"]["p90_ms"], v["previous_label"], v["previous"]["p50_ms"],
                         v["previous"]["p90_ms"], v["previous"]["p50_ms"] / max(v["new"]["p50_ms"], 1e-9), extra])
        lines.append(markdown_table(["part", "new", "p50 ms", "p90 ms", "previous", "p50 ms", "p90 ms", "speedup", "note"], rows))
        lines.append("")
    lines += _targets_12(res)
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    return "\n".join(lines)


def _targets_12(res: dict) -> list[str]:
    """Issue 12's targets beside this run's numbers (None where not measured)."""
    t = TARGETS_12
    wp = res.get("warm_plan") or {}
    rtp = min((v["p50_ms"] for k, v in wp.items() if k.startswith("rtp/") and "p50_ms" in v), default=None)
    wpp = min((v["p50_ms"] for k, v in wp.items() if k.startswith("wpp/") and "p50_ms" in v), default=None)
    c = res.get("cold_plan") or {}
    cnn = [r for r in res["models"].values() if r.get("model") in CNN_MODELS]
    # both sides single-threaded: with 2 threads on a loaded machine torch's spinning pool makes
    # the ratio meaningless
    speed = max((r["torch"]["1"].get("speedup_ort", 0) for r in cnn if "1" in r["torch"]), default=None)
    floor = min(((r["ort"]["1"]["p50_ms"] / r["floor_ms"]["1"]) for r in cnn if "1" in r["ort"] and r.get("floor_ms")), default=None)
    st = [r["int8_static"] for r in res["models"].values() if r.get("int8_static") and "error" not in r["int8_static"]]
    rows = [
        ["safety stage RTP p50 ms", (res.get("safety") or {}).get("p50_ms"), f"<= {t['safety_rtp_ms']:g}"],
        ["scene from depth p50 ms", (res.get("scene_from_depth") or {}).get("p50_ms"), f"<= {t['scene_from_depth_ms']:g}"],
        ["warm plan RTP p50 ms", rtp, f"<= {t['warm_plan_rtp_ms']:g}"],
        ["warm plan WPP p50 ms", wpp, f"<= {t['warm_plan_wpp_ms']:g}"],
        ["cold plan s", c.get("wall_s"), f"<= {t['cold_plan_s']:g}"],
        ["cold plan peak RSS MB", c.get("peak_rss_mb"), f"<= {t['peak_rss_mb']:g}"],
        ["torch eager / ORT, 1 thread (best CNN)", speed, f">= {t['ort_vs_torch']:g}"],
        ["ORT / FLOP floor, 1 thread (best CNN)", floor, f"<= {t['ort_vs_floor']:g}"],
        ["static int8 speedup (best)", max((q["speedup"] for q in st), default=None), f">= {t['int8_speedup']:g}"],
        ["static int8 contact shift max mm (best)", min((q["contact_shift_mm"]["max"] for q in st), default=None), f"<= {t['int8_contact_mm']:g}"],
    ]
    return ["## Issue 12 targets beside this run", "", markdown_table(["what", "measured", "target"], rows), ""]
