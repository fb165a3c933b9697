"""The floor of ``bench latency``: multiply-add FLOPs of an ONNX graph (needs the ``onnx`` package,
imported inside :func:`count_flops`: it is part of the training extra), and the floor measured
beside the model (:func:`same_load_floor`: the FLOPs at the rate of an SGEMM alternated with the
model's calls, on a machine whose load changes from minute to minute)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.io.zoo import ZOO_DIR, load_golden, load_manifest, load_model, session_options

__all__ = ["count_flops", "matmul_session", "same_load_floor", "ort_torch_floor"]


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


def matmul_session(n: int, threads: int):
    """An onnxruntime session of one float32 (n, n) @ (n, n) MatMul with ``threads`` intra-op
    threads (MLAS SGEMM: the dense peak the floor assumes, on the same runtime and threads)."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "peak",
                              [helper.make_tensor_value_info(k, TensorProto.FLOAT, [n, n]) for k in ("a", "b")],
                              [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return ort.InferenceSession(model.SerializeToString(), session_options(threads), providers=["CPUExecutionProvider"])


def same_load_floor(run_model, flops: int, threads: int, runs: int, warmup: int, n: int = 768) -> dict:
    """The floor measured beside the model: calls of ``run_model`` alternated with an (n, n) SGEMM
    on the same runtime and threads, so both see the same machine load. Per pair, the floor is
    ``flops`` at the SGEMM's rate in that pair; returns the SGEMM rate (GFLOP/s, p50 and best),
    the floor (ms, p50) and the model's time over its floor (p50 of the per-pair ratios)."""
    import time

    sess = matmul_session(n, threads)
    rng = np.random.default_rng(0)
    feed = {k: rng.standard_normal((n, n), dtype=np.float32) for k in ("a", "b")}
    for _ in range(warmup):
        run_model()
        sess.run(None, feed)
    tm, tg = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        run_model()
        t1 = time.perf_counter()
        sess.run(None, feed)
        tm.append(t1 - t0)
        tg.append(time.perf_counter() - t1)
    tm, tg = np.asarray(tm), np.asarray(tg)
    rate = 2.0 * n**3 / tg  # FLOP/s per pair
    floor = flops / rate
    return {"threads": threads, "sgemm_n": n, "sgemm_gflops_p50": float(np.median(rate) / 1e9), "sgemm_gflops_best": float(rate.max() / 1e9),
            "floor_p50_ms": float(np.median(floor) * 1e3), "model_p50_ms": float(np.median(tm) * 1e3),
            "model_over_floor_p50": float(np.median(tm / floor)), "runs": int(runs)}


def ort_torch_floor(model_id: str, zoo_dir: Path = ZOO_DIR, runs: int = 60, warmup: int = 5, threads: int = 1,
                    previous_graph: Path | None = None) -> dict:
    """The model path's issue-12 figures for one model at batch 1, each beside its anchor in the
    same process: the shipped session (:func:`deepmp_edge.io.zoo.load_model`, the runtime graph)
    over its same-load FLOP floor (:func:`same_load_floor`; FLOPs of the card's own file), torch
    eager of the same weights over it (calls alternated, ``export/bench_torch.py``; skipped
    without torch), and, given ``previous_graph``, that graph's time over the shipped one's
    (alternated, order flipped every pair: the A/B of a runtime-graph change)."""
    import time

    card = load_manifest(zoo_dir)["models"][model_id]
    zm = load_model(model_id, zoo_dir, threads=threads)
    golden, _ = load_golden(card, zoo_dir)
    feeds = {k: np.ascontiguousarray(v[:1], dtype=np.float32) for k, v in golden.items()}
    run = lambda: zm.session.run(None, feeds)  # noqa: E731
    out: dict = {"model": model_id, "graph": zm.path.name, "threads": threads,
                 "floor": same_load_floor(run, count_flops(Path(zoo_dir) / card["file"])["flops"], threads, runs, warmup)}
    try:
        import deepmp_edge.export.bench_torch as bt
    except ImportError as exc:
        out["torch"] = f"unavailable ({exc})"
    else:
        tmod, src = bt.torch_module(model_id, card, zoo_dir)
        bt.time_eager(tmod, feeds, threads, 0, warmup)
        t_ort, t_torch = [], []
        for _ in range(runs):
            t0 = time.perf_counter()
            run()
            t_ort.append(time.perf_counter() - t0)
            t_torch.append(bt.time_eager(tmod, feeds, threads, 1, 0)[0])
        out["torch"] = {"source": src, "torch_p50_ms": float(np.median(t_torch) * 1e3), "ort_p50_ms": float(np.median(t_ort) * 1e3),
                        "torch_over_ort": float(np.median(t_torch) / np.median(t_ort))}
    if previous_graph is not None:
        import onnxruntime as ort

        prev = ort.InferenceSession(str(previous_graph), session_options(threads), providers=["CPUExecutionProvider"])
        ta, tb = [], []
        for r in range(runs + warmup):
            for fn, t in ((run, ta), (lambda: prev.run(None, feeds), tb))[:: 1 if r % 2 else -1]:
                t0 = time.perf_counter()
                fn()
                t.append(time.perf_counter() - t0)
        ta, tb = np.asarray(ta[warmup:]), np.asarray(tb[warmup:])
        rng = np.random.default_rng(0)
        idx = rng.integers(0, len(ta), (1000, len(ta)))
        boots = np.median(tb[idx], axis=1) / np.median(ta[idx], axis=1)
        out["previous"] = {"graph": str(previous_graph), "shipped_p50_ms": float(np.median(ta) * 1e3), "previous_p50_ms": float(np.median(tb) * 1e3),
                           "previous_over_shipped": float(np.median(tb) / np.median(ta)),
                           "ci": [float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))]}
    return out
