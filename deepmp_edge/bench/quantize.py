"""int8 variants of a zoo model for ``bench latency``: dynamic quantisation, and static QDQ
calibrated on fresh frames of the training domain (:mod:`deepmp_edge.sim`), each timed beside
fp32 in the same run with how far its outputs move.

onnxruntime (and its quantisation tools, and ``onnx``) are imported inside the functions, as
everywhere in the runtime: importing this module costs nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.bench.ort_options import shipped_graph
from deepmp_edge.bench.timing import percentiles, time_calls, time_pair
from deepmp_edge.core.metrics import end_distances_mm
from deepmp_edge.core.preprocess import image_tensor
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.io.zoo import load_golden, session_options
from deepmp_edge.sim import generate
from deepmp_edge.sim.layout import load_dataset

__all__ = ["ort_session", "calibration_frames", "quantize_static_qdq", "STATIC_VARIANTS", "drop_outputs", "op_profile",
           "raw_contact_shift", "static_int8", "dynamic_int8"]


def ort_session(path: str | Path, threads: int, tuned: bool = True):
    """A CPU session with the zoo's tuned options, or (``tuned=False``) the previous ones
    (optimisation ALL and thread counts only: the anchor the tuned options are printed beside)."""
    import onnxruntime as ort

    if tuned:
        opts = session_options(threads)
    else:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def calibration_frames(samples: int, seed: int, tmp: Path, with_depth: bool = False, dataset_dir: Path | None = None) -> dict:
    """Network images (B, 3, 256, 256): ``samples`` frames drawn (seeded) from the RTP-RGBD set in
    ``dataset_dir`` when it exists (the training frames ``data/rtp-rgbd``, or the held-out
    ``data/heldout/rtp-rgbd``), else a small fresh set from :mod:`deepmp_edge.sim` (the training
    domain): the calibration and held-out frames of the static int8 model. ``source`` says which."""
    if dataset_dir is not None and (Path(dataset_dir) / "dataset.json").is_file():
        data = load_dataset(Path(dataset_dir), ProMPConfig.for_task("rtp"), load_depth=with_depth)
        idx = np.sort(np.random.default_rng(seed).choice(len(data.images), min(samples, len(data.images)), replace=False))
        return {"image": image_tensor(data.images[idx]), "dataset": data, "source": f"{dataset_dir} ({len(idx)} of {len(data.images)}, seed {seed})"}
    root = generate("rtp-rgbd", Path(tmp) / f"rtp-{seed}-{samples}", seed=seed, samples=samples, workers=1)
    data = load_dataset(root, ProMPConfig.for_task("rtp"), load_depth=with_depth)
    return {"image": image_tensor(data.images), "dataset": data, "source": f"fresh sim rtp-rgbd frames (seed {seed})"}


def quantize_static_qdq(src: str | Path, dst: str | Path, images: np.ndarray, exclude_last: bool = True,
                        reduce_range: bool = True, op_types: tuple | None = ("Conv", "Gemm"),
                        exclude_first_conv: bool = False, per_channel: bool = True, weight_type: str = "s8",
                        quant_format: str = "qdq", only: tuple | None = None) -> dict:
    """Static int8 (uint8 activations, min-max calibration on ``images`` (B, 3, 256, 256)) of an
    image-only model: ``op_types`` quantised (None: every type onnxruntime can), the ProMP map
    (MatMul with the basis) and, with ``exclude_last``, the output Gemm kept in float.

    ``weight_type`` 's8' (U8S8: int8 weights, with ``reduce_range`` 7-bit so that AVX2's
    ``vpmaddubsw`` cannot saturate) or 'u8' (U8U8); ``per_channel`` weight scales or one per
    tensor; ``quant_format`` 'qdq' (Quantize/Dequantize pairs that onnxruntime fuses into
    QLinearConv) or 'qoperator' (QLinearConv written by the quantiser); ``only``: names of the
    Conv/Gemm nodes to quantise (the rest of those types stay float)."""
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
    if only is not None:
        exclude += [n for n in gemms + convs if n not in set(only) and n not in exclude]
    quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ if quant_format == "qdq" else QuantFormat.QOperator,
                    per_channel=per_channel, reduce_range=reduce_range,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8 if weight_type == "s8" else QuantType.QUInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    op_types_to_quantize=list(op_types) if op_types else None, nodes_to_exclude=exclude)
    return {"calibration_frames": int(len(images)), "excluded": exclude, "size_bytes": Path(dst).stat().st_size}


#: The autoencoder's convolutions (the FLOPs: 7 of the graph's 15 Conv nodes, 93 % of its
#: multiply-adds): encoder then decoder, node names of the zoo's CNN graphs.
AE_ENCODER = ("node_conv2d", "node_conv2d_1", "node_conv2d_2")
AE_DECODER = ("node_conv2d_3", "node_conv2d_4", "node_conv2d_5", "node_conv2d_6_polyphase")
_ALL = ("Conv", "Gemm", "Relu", "MaxPool", "Resize")
#: Static int8 variants measured by the quantisation study: name -> (what, quantize_static_qdq keywords).
STATIC_VARIANTS = {
    "conv+gemm, per-channel, U8S8 7-bit (bench latency's)": ("Conv and Gemm only; Relu/MaxPool/Resize between them stay float", {}),
    "all ops, per-channel, U8S8 7-bit": ("Conv, Gemm, Relu, MaxPool, Resize quantised (QDQ pairs around Relu/MaxPool fold away)", {"op_types": _ALL}),
    "all ops, per-channel, U8U8": ("uint8 weights, full 8-bit range (no vpmaddubsw saturation)", {"op_types": _ALL, "weight_type": "u8", "reduce_range": False}),
    "all ops, per-tensor, U8S8 7-bit": ("one weight scale per tensor", {"op_types": _ALL, "per_channel": False}),
    "all ops, per-channel, U8S8, QOperator": ("QLinearConv written by the quantiser instead of QDQ pairs", {"op_types": _ALL, "quant_format": "qoperator"}),
    "autoencoder convs only, U8U8": ("the 7 autoencoder convs (93 % of the FLOPs) int8; the heads float", {"op_types": _ALL[2:] + ("Conv",), "weight_type": "u8", "reduce_range": False, "only": AE_ENCODER + AE_DECODER}),
    "decoder convs only, U8S8 7-bit": ("only the decoder (the OOD score's part) int8: the bottleneck it reads gets a QDQ pair the heads share", {"op_types": _ALL[2:] + ("Conv",), "only": AE_DECODER}),
}


def drop_outputs(src: str | Path, dst: str | Path, names: tuple[str, ...]) -> dict:
    """Copy of a graph without the outputs ``names`` and every node only they needed (the
    "skip what the plan does not use" graph: without ``ood_score`` the decoder goes)."""
    import onnx

    model = onnx.load(str(src))
    g = model.graph
    keep_out = [o for o in g.output if o.name not in set(names)]
    need = {o.name for o in keep_out}
    kept = []
    for n in reversed(list(g.node)):
        if any(o in need for o in n.output):
            kept.append(n)
            need |= {i for i in n.input if i}
    kept.reverse()
    del g.output[:]
    g.output.extend(keep_out)
    del g.node[:]
    g.node.extend(kept)
    used = {i for n in kept for i in n.input}
    inits = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    onnx.save(model, str(dst))
    return {"nodes": len(kept), "outputs": [o.name for o in keep_out]}


def op_profile(path: str | Path, feed: dict, threads: int = 1, runs: int = 40, skip: int = 10) -> dict:
    """onnxruntime's own per-node kernel times (``SessionOptions.enable_profiling``) of the
    optimised graph: per op type the median total us per call and the node count, and the nodes
    by time. Shows what the optimiser made of a graph: QDQ pairs fused into QLinearConv or left
    as Quantize/Dequantize around float ops, layout transposes (NCHWc reorders, NHWC Transpose)."""
    import json
    import tempfile

    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="deepmp-prof-") as tmp:
        o = session_options(threads)
        o.enable_profiling = True
        o.profile_file_prefix = str(Path(tmp) / "p")
        sess = ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])
        for _ in range(runs + skip):
            sess.run(None, feed)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per: dict[tuple, list] = {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per.setdefault((e["name"][:-len("_kernel_time")], e["args"].get("op_name", "?")), []).append(e["dur"])
    nodes = sorted(((float(np.median(v[skip:] or v)), k[1], k[0]) for k, v in per.items()), reverse=True)
    by_op: dict[str, dict] = {}
    for us, op, _ in nodes:
        d = by_op.setdefault(op, {"us": 0.0, "nodes": 0})
        d["us"] += us
        d["nodes"] += 1
    total = sum(us for us, _, _ in nodes)
    return {"total_us": total, "by_op": dict(sorted(by_op.items(), key=lambda kv: -kv[1]["us"])),
            "top": [{"node": n, "op": op, "us": us} for us, op, n in nodes[:8]], "threads": threads, "runs": runs}


def raw_contact_shift(ref_path: str | Path, q_path: str | Path, images: np.ndarray, threads: int = 1) -> dict:
    """How far the raw network's contact point (forward kinematics of the trajectory's last
    sample) moves from ``ref_path``'s to ``q_path``'s, per image (B, 3, 256, 256), mm; and the
    OOD score's relative change."""
    outs = []
    for p in (ref_path, q_path):
        s = ort_session(p, threads)
        names = [o.name for o in s.get_outputs()]
        outs.append(dict(zip(names, s.run(names, {"image": np.ascontiguousarray(images, np.float32)}))))
    a, b = outs
    shift = end_distances_mm(b["trajectory"].astype(float), a["trajectory"].astype(float))
    out = {"frames": int(len(images)), "shift_mm": shift.tolist(), **_spread(shift)}
    if "ood_score" in a and "ood_score" in b:
        rel = np.abs(b["ood_score"].astype(float) - a["ood_score"]) / np.abs(a["ood_score"])
        out["ood_rel_p50"], out["ood_rel_max"] = float(np.median(rel)), float(rel.max())
    return out


def _spread(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"p50": None, "p90": None, "max": None, "n": 0}
    return {"p50": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(x.max()), "n": int(x.size)}


def static_int8(model_id: str, card: dict, zoo_dir: Path, threads: int, runs: int, warmup: int, tmp: Path,
                calib: np.ndarray, held: np.ndarray) -> dict:
    """Static QDQ int8 of one image-only model: latency beside fp32 (same options, same run) and
    how far the contact point moves (forward kinematics of the last trajectory sample) on
    held-out frames; ``default_ok`` says whether it meets the bar to become the default
    (contact moves <= 2 mm on every held-out frame and >= 1.5x faster at p50)."""
    if [i["name"] for i in card["inputs"]] != ["image"]:
        return {"error": "not an image-only model (static calibration set has images only)"}
    src = Path(zoo_dir) / card["file"]
    shipped, _ = shipped_graph(model_id, Path(zoo_dir))  # fp32 as the runtime runs it (its runtime graph)
    dst = tmp / f"{model_id}.qdq.onnx"
    try:
        info = quantize_static_qdq(src, dst, calib)
    except Exception as exc:  # quantisation raises many types for unsupported graphs
        return {"error": f"quantize_static failed: {type(exc).__name__}: {str(exc)[:200]}"}
    ref, q8 = ort_session(shipped, threads), ort_session(dst, threads)
    info["fp32_graph"] = shipped.name
    names = [o.name for o in ref.get_outputs()]
    a = dict(zip(names, ref.run(names, {"image": held.astype(np.float32)})))
    b = dict(zip(names, q8.run(names, {"image": held.astype(np.float32)})))
    shift = end_distances_mm(b["trajectory"].astype(float), a["trajectory"].astype(float))
    feed = {"image": np.ascontiguousarray(held[:1], dtype=np.float32)}
    t_fp, t_q = time_pair(lambda: ref.run(None, feed), lambda: q8.run(None, feed), runs, warmup)  # same machine load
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


def dynamic_int8(model_id: str, card: dict, zoo_dir: Path, feeds: dict, threads: int, runs: int, warmup: int, tmp: Path) -> dict:
    """Dynamic int8 (``quantize_dynamic``) of one model: latency and how far its outputs move on the golden inputs."""
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
    except ImportError as exc:
        return {"error": f"onnxruntime.quantization unavailable ({exc})"}

    dst = tmp / f"{model_id}.int8.onnx"
    try:
        quantize_dynamic(str(Path(zoo_dir) / card["file"]), str(dst), weight_type=QuantType.QInt8)
        sess = ort_session(dst, threads)
    except Exception as exc:  # quantisation raises many types for unsupported graphs
        return {"error": f"quantize_dynamic failed: {type(exc).__name__}: {str(exc)[:200]}"}
    ref = ort_session(Path(zoo_dir) / card["file"], threads)
    golden, _ = load_golden(card, zoo_dir)
    gfeed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in golden.items()}
    names = [o.name for o in ref.get_outputs()]
    a = dict(zip(names, ref.run(names, gfeed)))
    b = dict(zip(names, sess.run(names, gfeed)))
    d_traj = float(np.max(np.abs(a["trajectory"].astype(float) - b["trajectory"])))
    d_ed = end_distances_mm(b["trajectory"].astype(float), a["trajectory"].astype(float))
    t = time_calls(lambda: sess.run(None, feeds), runs, warmup)
    return {
        "threads": threads,
        **percentiles(t),
        "size_bytes": dst.stat().st_size,
        "n_inputs_compared": int(len(next(iter(gfeed.values())))),
        "max_abs_trajectory_rad": d_traj,
        "max_contact_shift_mm": float(np.max(d_ed)),
        "max_abs_ood_score": float(np.max(np.abs(a["ood_score"] - b["ood_score"]))),
    }
