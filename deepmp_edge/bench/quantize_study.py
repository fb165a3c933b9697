"""Why static int8 is slower than fp32 on the robot PC's CPU, and what the model path can gain
instead (issue 12): ``python -m deepmp_edge.bench.quantize_study [--out benchmarks/results/quantize.md]``.

Measured in one process, every int8 or alternative graph timed in calls alternated with the
shipped fp32 graph (the card's runtime graph, the zoo's tuned session, same threads; the order
flips every pair), the ratio's 95 % interval a bootstrap over the pairs:

- the static QDQ variants of :data:`deepmp_edge.bench.quantize.STATIC_VARIANTS` (per-channel vs
  per-tensor, U8S8 7-bit vs U8U8, QDQ vs QOperator, which ops): speed, and the raw network's
  contact shift (forward kinematics of the trajectory's last sample) on held-out frames;
- onnxruntime's per-op profile of fp32 and int8 (what the optimiser fused, what stayed float);
- one Conv+Relu of each of the model's shapes alone, fp32 vs int8, and a large GEMM: the
  int8 kernels' ceiling on this CPU (AVX2 + FMA, no AVX-512, no VNNI);
- the graph without the decoder (no ``ood_score``: what skipping the autoencoder would save);
- the conditioned plan (``Planner.plan``, the product) on the same held-out frames with the int8
  graph in place of the fp32 one: its contact point's shift and whether the verdicts agree.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from deepmp_edge.bench.flops import ort_torch_floor
from deepmp_edge.bench.ort_options import _ratio_ci, shipped_graph
from deepmp_edge.bench.quantize import (STATIC_VARIANTS, _spread, calibration_frames, drop_outputs, op_profile, ort_session,
                                        quantize_static_qdq, raw_contact_shift)
from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.io.files import write_json
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.io.zoo import ZOO_DIR, ZooModel, load_manifest, session_options
from deepmp_edge.planning.planner import Planner

__all__ = ["alternate", "conv_shapes", "gemm_ceiling", "plan_contact_shift", "run_study", "write_markdown", "write_targets"]


def alternate(a, b, runs: int, warmup: int = 5) -> dict:
    """Wall durations (s) of ``a`` and ``b``, one of each per pair, the order flipped every pair;
    ``speedup`` = p50(a) / p50(b) (> 1: b is faster) with its bootstrap 95 % interval."""
    for _ in range(warmup):
        a(), b()
    ta, tb = [], []
    for r in range(runs):
        for fn, t in ((a, ta), (b, tb)) if r % 2 == 0 else ((b, tb), (a, ta)):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    ta, tb = np.asarray(ta), np.asarray(tb)
    r, lo, hi = _ratio_ci(tb, ta)
    return {"a_p50_ms": float(np.median(ta) * 1e3), "b_p50_ms": float(np.median(tb) * 1e3), "speedup": r, "ci": [lo, hi], "pairs": runs}


def _conv_model(ci: int, co: int, h: int, seed: int):
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w = numpy_helper.from_array((rng.standard_normal((co, ci, 3, 3)) * 0.2).astype(np.float32), "w")
    b = numpy_helper.from_array(np.zeros(co, np.float32), "b")
    g = helper.make_graph([helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1]), helper.make_node("Relu", ["c"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, ci, h, h])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, co, h, h])], [w, b])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 20)])


def conv_shapes(shapes: list[tuple[int, int, int]], tmp: Path, runs: int) -> list[dict]:
    """One Conv 3x3 + Relu per (Cin, Cout, H) alone: fp32 (NCHWc) vs static QDQ int8 (QLinearConv,
    U8S8 7-bit and U8U8, per-channel; the graph's float input quantised and its output
    dequantised, as between two float ops), alternated, 1 thread."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    rows = []
    for k, (ci, co, h) in enumerate(shapes):
        src = tmp / f"conv{k}.onnx"
        onnx.save(_conv_model(ci, co, h, k), str(src))
        x = np.random.default_rng(k).random((4, 1, ci, h, h), dtype=np.float32)

        class Reader(CalibrationDataReader):
            def __init__(self):
                self.it = iter([{"x": v} for v in x])

            def get_next(self):
                return next(self.it, None)

        fp = ort_session(src, 1)
        row = {"cin": ci, "cout": co, "hw": h, "mmac": ci * co * 9 * h * h / 1e6}
        for name, wt, rr in (("u8s8", QuantType.QInt8, True), ("u8u8", QuantType.QUInt8, False)):
            dst = tmp / f"conv{k}_{name}.onnx"
            quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=rr,
                            activation_type=QuantType.QUInt8, weight_type=wt)
            q = ort_session(dst, 1)
            t = alternate(lambda: fp.run(None, {"x": x[0]}), lambda: q.run(None, {"x": x[0]}), runs)
            row["fp32_ms"], row[f"{name}_ms"], row[f"{name}_speedup"], row[f"{name}_ci"] = t["a_p50_ms"], t["b_p50_ms"], t["speedup"], t["ci"]
        row["fp32_gmac_s"] = row["mmac"] / row["fp32_ms"]
        rows.append(row)
    return rows


def gemm_ceiling(n: int, runs: int) -> dict:
    """An (n, n) @ (n, n) product: float32 MatMul (MLAS SGEMM) vs MatMulInteger (MLAS QGEMM, U8S8 and
    U8U8, weights constant so prepacked), alternated, 1 thread: int8's best case on this CPU."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)

    def sess(kind: str):
        if kind == "fp32":
            b, t_in, t_out, op = rng.standard_normal((n, n)).astype(np.float32), TensorProto.FLOAT, TensorProto.FLOAT, "MatMul"
        else:
            b = rng.integers(-64, 64, (n, n)).astype(np.int8) if kind == "u8s8" else rng.integers(0, 255, (n, n)).astype(np.uint8)
            t_in, t_out, op = TensorProto.UINT8, TensorProto.INT32, "MatMulInteger"
        g = helper.make_graph([helper.make_node(op, ["a", "b"], ["c"])], "g", [helper.make_tensor_value_info("a", t_in, [n, n])],
                              [helper.make_tensor_value_info("c", t_out, [n, n])], [numpy_helper.from_array(b, "b")])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        return ort.InferenceSession(m.SerializeToString(), session_options(1), providers=["CPUExecutionProvider"])

    fa = {"a": rng.standard_normal((n, n)).astype(np.float32)}
    qa = {"a": rng.integers(0, 255, (n, n)).astype(np.uint8)}
    fp = sess("fp32")
    out = {"n": n}
    for kind in ("u8s8", "u8u8"):
        q = sess(kind)
        t = alternate(lambda: fp.run(None, fa), lambda: q.run(None, qa), runs)
        out[f"fp32_gflops_vs_{kind}"] = 2 * n ** 3 / t["a_p50_ms"] / 1e6
        out[f"{kind}_gops"], out[f"{kind}_speedup"], out[f"{kind}_ci"] = 2 * n ** 3 / t["b_p50_ms"] / 1e6, t["speedup"], t["ci"]
    return out


def plan_contact_shift(model: str, graphs: dict[str, Path], frames_dir: Path, n: int, threads: int = 1) -> dict:
    """``Planner.plan`` (RTP, conditioned: the product) on the first ``n`` frames of a dataset
    folder with each graph of ``graphs`` (name -> .onnx; the first is the reference) run in place of
    the zoo's session (the planner's loaded ZooModel swapped: same card, same threads). Per graph:
    the contact point's shift from the reference's plan (mm, frames both accepted) and the
    frames whose verdict (accepted / refused and why) differs."""
    planner = Planner(model=model, threads=threads)
    mid = planner.model_id("rtp")
    card = load_manifest(planner.zoo_dir)["models"][mid]
    intr = Intrinsics.from_dict(card["intrinsics"])
    stems = sorted(p.stem for p in (Path(frames_dir) / "color_img").glob("*.png"))[:n]
    results: dict[str, list] = {}
    for name, path in graphs.items():
        planner._models[mid] = ZooModel(mid, card, Path(path), threads, graph="runtime")  # the graph under test
        res = []
        for s in stems:
            rgb = read_image(Path(frames_dir) / "color_img" / f"{s}.png", intr)
            depth = read_depth(Path(frames_dir) / "depth" / f"{s}.npy", intr)
            try:
                plan = planner.plan(rgb, depth, "rtp")
                res.append(("ok", np.asarray(plan.contact_end, float), plan.raw_trajectory[-1].copy()))
            except Refusal as exc:
                res.append((type(exc).__name__, None, None))
        results[name] = res
    ref_name = next(iter(graphs))
    ref = results[ref_name]
    out = {"frames": len(stems), "reference": ref_name, "reference_accepted": sum(r[0] == "ok" for r in ref), "graphs": {}}
    for name, res in list(results.items())[1:]:
        both = [(a[1], b[1]) for a, b in zip(ref, res) if a[0] == b[0] == "ok"]
        shift = np.array([1000 * np.linalg.norm(x - y) for x, y in both])
        differ = [f"{s}: {a[0]} -> {b[0]}" for s, a, b in zip(stems, ref, res) if a[0] != b[0]]
        out["graphs"][name] = {"accepted": sum(r[0] == "ok" for r in res), "both_accepted": len(both), "shift_mm": shift.tolist(),
                               **_spread(shift), "verdicts_differ": differ}
    return out


def run_study(model_id: str = "cnn_residual-rtp", zoo_dir: Path = ZOO_DIR, runs: int = 40, calib_n: int = 64,
              held_n: int = 100, plan_n: int = 100, log=print) -> dict:
    """The whole study (module docstring); returns a JSON-able dict."""
    zoo_dir = Path(zoo_dir)
    fp32_path, _ = shipped_graph(model_id, zoo_dir)
    out: dict = {"model": model_id, "fp32_graph": fp32_path.name, "threads": 1, "load_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory(prefix="deepmp-q8-") as td:
        tmp = Path(td)
        calib = calibration_frames(calib_n, 11, tmp, dataset_dir=Path("data/rtp-rgbd"))
        held = calibration_frames(held_n, 12, tmp, dataset_dir=Path("data/heldout/rtp-rgbd"))
        out["calibration"], out["held_out"] = calib["source"], held["source"]
        x1 = {"image": np.ascontiguousarray(held["image"][:1], np.float32)}
        fp = ort_session(fp32_path, 1)
        out["variants"], paths = {}, {}
        for name, (what, kw) in STATIC_VARIANTS.items():
            log(f"variant {name}")
            dst = tmp / f"v{len(paths)}.onnx"
            info = quantize_static_qdq(fp32_path, dst, calib["image"], **kw)
            q = ort_session(dst, 1)
            out["variants"][name] = {"what": what, "size_bytes": info["size_bytes"], "time": alternate(lambda: fp.run(None, x1), lambda: q.run(None, x1), runs),
                                     "raw": raw_contact_shift(fp32_path, dst, held["image"])}
            paths[name] = dst
        enc = tmp / "encoder_only.onnx"
        drop_outputs(fp32_path, enc, ("ood_score",))
        e = ort_session(enc, 1)
        out["no_decoder"] = alternate(lambda: fp.run(None, x1), lambda: e.run(None, x1), runs)
        log("profiles")
        first, fastest = next(iter(paths)), max(out["variants"], key=lambda k: out["variants"][k]["time"]["speedup"])
        out["profiles"] = {"fp32": op_profile(fp32_path, x1), first: op_profile(paths[first], x1)}
        if fastest != first:
            out["profiles"][fastest] = op_profile(paths[fastest], x1)
        log("conv shapes, gemm")
        out["conv_shapes"] = conv_shapes([(3, 16, 256), (16, 8, 128), (8, 16, 128), (16, 12, 128), (32, 32, 64), (64, 64, 64)], tmp, runs)
        out["gemm"] = gemm_ceiling(768, 30)
        best_raw = min(out["variants"], key=lambda k: out["variants"][k]["raw"]["max"])
        log(f"conditioned plans ({first}, {best_raw})")
        graphs = {"fp32": fp32_path, first: paths[first]}
        graphs[best_raw] = paths[best_raw]
        model = model_id.rsplit("-", 1)[0]
        out["plans"] = plan_contact_shift(model, graphs, Path("data/heldout/rtp-rgbd"), plan_n)
    out["load_end"] = list(os.getloadavg())
    return out


def _f(x, d: int = 3) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def write_markdown(res: dict, path: Path) -> None:
    """benchmarks/results/quantize.md from :func:`run_study`'s dict (the hand-written findings
    are kept in the page above the generated part)."""
    L = ["<!-- quantize-study:begin (generated by deepmp_edge/bench/quantize_study.py) -->", "",
         f"Model {res['model']} (fp32 = `{res['fp32_graph']}`, the zoo's tuned session), 1 thread; calibration {res['calibration']}; "
         f"held-out {res['held_out']}. 1-min load {res['load_start'][0]:.2f} at the start, {res['load_end'][0]:.2f} at the end "
         "(2 cores shared with 3 other engineers). Speedup = fp32 p50 / variant p50 over calls alternated in pairs (order flipped "
         "every pair), [95 % bootstrap interval].", "",
         "### Static int8 variants: speed and the raw network's contact shift", "",
         "| variant | what | fp32 p50 ms | int8 p50 ms | speedup | 95 % CI | raw contact shift p50 / p90 / max mm | OOD score rel. change p50 / max |",
         "|---|---|---|---|---|---|---|---|"]
    for name, v in res["variants"].items():
        t, r = v["time"], v["raw"]
        L.append(f"| {name} | {v['what']} | {_f(t['a_p50_ms'], 2)} | {_f(t['b_p50_ms'], 2)} | {_f(t['speedup'])} | [{_f(t['ci'][0])}, {_f(t['ci'][1])}] | "
                 f"{_f(r['p50'], 2)} / {_f(r['p90'], 2)} / {_f(r['max'], 2)} | {_f(r.get('ood_rel_p50'))} / {_f(r.get('ood_rel_max'))} |")
    nd = res["no_decoder"]
    L += ["", f"Graph without the decoder (the `ood_score` output dropped; weights and trajectory bit-identical): {_f(nd['a_p50_ms'], 2)} -> "
          f"{_f(nd['b_p50_ms'], 2)} ms, speedup {_f(nd['speedup'])} [{_f(nd['ci'][0])}, {_f(nd['ci'][1])}].", "",
          "### onnxruntime's per-op profile (median us per call, optimised graph)", ""]
    for name, p in res["profiles"].items():
        ops = ", ".join(f"{op} {d['us']:.0f} ({d['nodes']})" for op, d in list(p["by_op"].items())[:9])
        L.append(f"- **{name}**: total {p['total_us']:.0f} us; by op (nodes): {ops}")
    L += ["", "### One Conv 3x3 + Relu alone, fp32 (NCHWc) vs static int8 (QLinearConv), 1 thread", "",
          "| Cin -> Cout @ HxW | MMAC | fp32 ms | fp32 GMAC/s | U8S8 7-bit ms | speedup [CI] | U8U8 ms | speedup [CI] |", "|---|---|---|---|---|---|---|---|"]
    for r in res["conv_shapes"]:
        L.append(f"| {r['cin']} -> {r['cout']} @ {r['hw']} | {r['mmac']:.1f} | {_f(r['fp32_ms'])} | {r['fp32_gmac_s']:.1f} | {_f(r['u8s8_ms'])} | "
                 f"{_f(r['u8s8_speedup'], 2)} [{_f(r['u8s8_ci'][0], 2)}, {_f(r['u8s8_ci'][1], 2)}] | {_f(r['u8u8_ms'])} | "
                 f"{_f(r['u8u8_speedup'], 2)} [{_f(r['u8u8_ci'][0], 2)}, {_f(r['u8u8_ci'][1], 2)}] |")
    g = res["gemm"]
    L += ["", f"GEMM {g['n']}x{g['n']}x{g['n']}, 1 thread: U8S8 {g['u8s8_gops']:.1f} GOP/s beside fp32 {g['fp32_gflops_vs_u8s8']:.1f} GFLOP/s "
          f"(speedup {_f(g['u8s8_speedup'], 2)} [{_f(g['u8s8_ci'][0], 2)}, {_f(g['u8s8_ci'][1], 2)}]); U8U8 {g['u8u8_gops']:.1f} GOP/s beside fp32 {g['fp32_gflops_vs_u8u8']:.1f} "
          f"(speedup {_f(g['u8u8_speedup'], 2)} [{_f(g['u8u8_ci'][0], 2)}, {_f(g['u8u8_ci'][1], 2)}]).", "",
          "### The conditioned plan (Planner.plan, RTP) with the int8 graph in place of fp32", ""]
    pl = res["plans"]
    L.append(f"{pl['frames']} held-out frames; fp32 accepted {pl['reference_accepted']}.")
    L += ["", "| graph | accepted | both accepted | contact_end shift p50 / p90 / max mm | verdicts that differ |", "|---|---|---|---|---|"]
    for name, v in pl["graphs"].items():
        L.append(f"| {name} | {v['accepted']} | {v['both_accepted']} | {_f(v['p50'], 3)} / {_f(v['p90'], 3)} / {_f(v['max'], 3)} | "
                 f"{len(v['verdicts_differ'])}{': ' + '; '.join(v['verdicts_differ'][:6]) if v['verdicts_differ'] else ''} |")
    L += ["", "<!-- quantize-study:end -->", ""]
    _write_block(Path(path), "quantize-study", L)


def _write_block(path: Path, tag: str, lines: list[str]) -> None:
    """Replace the page's ``<!-- tag:begin ... -->`` .. ``<!-- tag:end -->`` block by ``lines``
    (appended when absent); the rest of the page (the hand-written findings) is kept."""
    text = path.read_text() if path.is_file() else "# Static int8 and the model path (issue 12)\n\n"
    begin, end_mark = text.find(f"<!-- {tag}:begin"), f"<!-- {tag}:end -->"
    end = text.find(end_mark)
    text = (text[:begin] + "\n".join(lines) + text[end + len(end_mark) + 1:]) if begin >= 0 and end >= 0 else text + "\n" + "\n".join(lines)
    path.write_text(text)


def write_targets(rows: list[dict], path: Path) -> None:
    """The model-path targets block (:func:`deepmp_edge.bench.flops.ort_torch_floor` per model)."""
    L = ["<!-- model-path-targets:begin (generated by deepmp_edge/bench/quantize_study.py --targets) -->", "",
         "| model | graph | 1-min load | ORT p50 ms | same-load floor ms (SGEMM GFLOP/s) | ORT / floor (target <= 1.5) | torch eager p50 ms | torch / ORT (target >= 3) | previous graph / shipped [95 % CI] |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, t, p = r["floor"], r.get("torch"), r.get("previous")
        tt = (f"{t['torch_p50_ms']:.2f} | {t['torch_over_ort']:.2f}") if isinstance(t, dict) else "- | -"
        pp = f"{p['previous_over_shipped']:.3f} [{p['ci'][0]:.3f}, {p['ci'][1]:.3f}]" if p else "-"
        L.append(f"| {r['model']} | {r['graph']} | {r['load']:.2f} | {f['model_p50_ms']:.2f} | {f['floor_p50_ms']:.2f} ({f['sgemm_gflops_p50']:.1f}) | "
                 f"{f['model_over_floor_p50']:.3f} | {tt} | {pp} |")
    L += ["", "<!-- model-path-targets:end -->", ""]
    _write_block(Path(path), "model-path-targets", L)


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="cnn_residual-rtp")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--plans", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/quantize.md"))
    ap.add_argument("--targets", nargs="*", metavar="MODEL", help="only the ORT / floor / torch figures of these models")
    ap.add_argument("--previous", type=Path, help="folder with the previous <model>.runtime.onnx, timed against the shipped graph")
    ap.add_argument("--repeat", type=int, default=1, help="--targets: rows per model (the machine's speed drifts)")
    ap.add_argument("--append", action="store_true", help="--targets: keep the rows already in <out>-targets.json")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.targets:
        old = args.out.with_name(args.out.stem + "-targets.json")
        rows = json.loads(old.read_text()) if args.append and old.is_file() else []
        for _ in range(args.repeat):
            for mid in args.targets:
                prev = args.previous / f"{mid}.runtime.onnx" if args.previous else None
                rows.append({**ort_torch_floor(mid, runs=args.runs, previous_graph=prev if prev and prev.is_file() else None), "load": os.getloadavg()[0]})
                print(rows[-1]["model"], rows[-1]["floor"]["model_over_floor_p50"], flush=True)
        write_json(args.out.with_name(args.out.stem + "-targets.json"), rows)
        write_targets(rows, args.out)
        return 0
    res = run_study(args.model, runs=args.runs, plan_n=args.plans)
    write_json(args.out.with_suffix(".json"), res)
    write_markdown(res, args.out)
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
