"""Each onnxruntime session option of the zoo's tuned session, measured one at a time for
``bench latency``: every variant changes ONE thing from the tuned session
(:func:`deepmp_edge.io.zoo.session_options` on the card's runtime graph) and is timed in calls
alternated with it (same machine load), wall time and process CPU time (``time.process_time``:
all of onnxruntime's threads; on a shared machine it moves less than the wall time).

Also the session creation time (what a cold ``deepmp-edge plan`` pays once) of the tuned session
and of a pre-optimised ORT-format copy (optimised once, loaded with optimisation off).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.bench.timing import percentiles
from deepmp_edge.io.zoo import load_manifest, runtime_record, session_options

__all__ = ["VARIANTS", "shipped_graph", "time_pair_cpu", "option_sweep", "session_creation"]


def shipped_graph(model_id: str, zoo_dir: Path) -> tuple[Path, dict | None]:
    """The graph :func:`deepmp_edge.io.zoo.load_model` runs for ``model_id`` (its current runtime
    graph, else its own file) and the runtime record (None without one)."""
    manifest = load_manifest(zoo_dir)
    rec = runtime_record(model_id, manifest)
    return Path(zoo_dir) / (rec["file"] if rec else manifest["models"][model_id]["file"]), rec


def _variant(threads: int, change: Callable | None = None):
    opts = session_options(threads)
    if change is not None:
        change(opts)
    return opts


def _set(attr: str, value) -> Callable:
    def f(o):
        setattr(o, attr, value)
    return f


def _entry(key: str, value: str) -> Callable:
    return lambda o: o.add_session_config_entry(key, value)


def _variants():
    import onnxruntime as ort

    L = ort.GraphOptimizationLevel
    return {
        # name: (what changes, options change, disabled optimizers, use the model file instead of the runtime graph)
        "model file (no runtime graph)": ("the card's own .onnx instead of its runtime graph", None, (), True),
        "optimisation BASIC": ("graph_optimization_level = ORT_ENABLE_BASIC", _set("graph_optimization_level", L.ORT_ENABLE_BASIC), (), False),
        "optimisation EXTENDED": ("graph_optimization_level = ORT_ENABLE_EXTENDED (no NCHWc layout)", _set("graph_optimization_level", L.ORT_ENABLE_EXTENDED), (), False),
        "ALL without NCHWc": ("disabled_optimizers = [NchwcTransformer]", None, ("NchwcTransformer",), False),
        "spinning on": ("session.intra_op.allow_spinning = 1", _entry("session.intra_op.allow_spinning", "1"), (), False),
        "memory arena off": ("enable_cpu_mem_arena = False", _set("enable_cpu_mem_arena", False), (), False),
        "memory pattern off": ("enable_mem_pattern = False", _set("enable_mem_pattern", False), (), False),
        "parallel execution": ("execution_mode = ORT_PARALLEL, inter_op_num_threads = 2",
                               lambda o: (setattr(o, "execution_mode", ort.ExecutionMode.ORT_PARALLEL), setattr(o, "inter_op_num_threads", 2)), (), False),
        "denormals flushed": ("session.set_denormal_as_zero = 1", _entry("session.set_denormal_as_zero", "1"), (), False),
    }


#: The variant names :func:`option_sweep` measures (each changes one thing from the tuned session).
VARIANTS = ("model file (no runtime graph)", "optimisation BASIC", "optimisation EXTENDED", "ALL without NCHWc", "spinning on",
            "memory arena off", "memory pattern off", "parallel execution", "denormals flushed")


def time_pair_cpu(a: Callable[[], object], b: Callable[[], object], runs: int, warmup: int) -> dict:
    """``a`` and ``b`` called alternately: their wall and process-CPU durations (s)."""
    for _ in range(warmup):
        a()
        b()
    out = {"a_wall": [], "a_cpu": [], "b_wall": [], "b_cpu": []}
    for _ in range(runs):
        for k, fn in (("a", a), ("b", b)):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            out[f"{k}_cpu"].append(time.process_time() - c0)
            out[f"{k}_wall"].append(time.perf_counter() - t0)
    return out


def _ratio_ci(a: np.ndarray, b: np.ndarray, seed: int = 0, n_boot: int = 1000) -> tuple[float, float, float]:
    """Median of b over median of a with a 95 % bootstrap interval (pairs resampled together)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n_boot, len(a)))
    boots = np.median(b[idx], axis=1) / np.median(a[idx], axis=1)
    return float(np.median(b) / np.median(a)), float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def option_sweep(model_id: str, card: dict, zoo_dir: Path, feeds: dict, threads: int, runs: int, warmup: int,
                 variants: tuple[str, ...] = VARIANTS) -> dict:
    """Each variant against the tuned session, alternated; ``ratio`` = variant p50 / tuned p50
    (> 1: the tuned setting is faster) with a bootstrap 95 % interval, for wall and CPU time, and
    the largest output difference from the tuned session."""
    import onnxruntime as ort

    zoo_dir = Path(zoo_dir)
    tuned_path, rec = shipped_graph(model_id, zoo_dir)
    tuned = ort.InferenceSession(str(tuned_path), session_options(threads), providers=["CPUExecutionProvider"])
    ref = tuned.run(None, feeds)
    table = _variants()
    out: dict = {"threads": threads, "tuned_graph": tuned_path.name, "variants": {}}
    for name in variants:
        what, change, disabled, own_file = table[name]
        if own_file and rec is None:
            continue
        path = zoo_dir / card["file"] if own_file else tuned_path
        sess = ort.InferenceSession(str(path), _variant(threads, change), providers=["CPUExecutionProvider"],
                                    disabled_optimizers=list(disabled))
        got = sess.run(None, feeds)
        diff = max(float(np.max(np.abs(x.astype(np.float64) - y))) for x, y in zip(ref, got))
        t = time_pair_cpu(lambda: tuned.run(None, feeds), lambda: sess.run(None, feeds), runs, warmup)
        a_w, b_w, a_c, b_c = (np.asarray(t[k]) for k in ("a_wall", "b_wall", "a_cpu", "b_cpu"))
        rw, rc = _ratio_ci(a_w, b_w), _ratio_ci(a_c, b_c)
        out["variants"][name] = {
            "change": what, "max_abs_vs_tuned": diff,
            "tuned": {**percentiles(a_w), "cpu_p50_ms": float(np.median(a_c) * 1e3)},
            "variant": {**percentiles(b_w), "cpu_p50_ms": float(np.median(b_c) * 1e3)},
            "ratio_wall": rw[0], "ratio_wall_ci": [rw[1], rw[2]], "ratio_cpu": rc[0], "ratio_cpu_ci": [rc[1], rc[2]],
        }
    return out


def session_creation(model_id: str, zoo_dir: Path, threads: int = 1, repeats: int = 5) -> dict:
    """Session creation (ms, median of ``repeats``) of the tuned session on the runtime graph and
    of a pre-optimised ORT-format copy of it (optimised once here, then loaded with optimisation
    off: what a zoo could ship; it is tied to this CPU's instruction set because of NCHWc)."""
    import onnxruntime as ort

    src, _ = shipped_graph(model_id, Path(zoo_dir))

    def create(path: Path, opts_fn) -> float:
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            ort.InferenceSession(str(path), opts_fn(), providers=["CPUExecutionProvider"])
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts) * 1e3)

    with tempfile.TemporaryDirectory(prefix="deepmp-ortfmt-") as tmp:
        ort_path = Path(tmp) / "model.ort"
        o = session_options(threads)
        o.optimized_model_filepath = str(ort_path)
        o.add_session_config_entry("session.save_model_format", "ORT")
        ort.InferenceSession(str(src), o, providers=["CPUExecutionProvider"])

        def preopt():
            p = session_options(threads)
            p.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            return p

        return {"graph": src.name, "tuned_onnx_ms": create(src, lambda: session_options(threads)),
                "preoptimised_ort_format_ms": create(ort_path, preopt), "repeats": repeats}
