"""Torch eager timing of the zoo's weights, for ``deepmp-edge bench latency`` (needs torch).

The benchmark compares onnxruntime with torch eager *of the same weights in the same process*.
:func:`torch_module` rebuilds the model, in this order of preference:

1. from its training checkpoint ``checkpoints/<model_id>.pt`` (:func:`deepmp_edge.export.zoo_build.checkpoint_graph`);
2. from the ONNX file's initializers, matched to the module's ``state_dict`` by name and shape
   (the exporter keeps parameter names), when every parameter and buffer is found;
3. otherwise the same architecture with its initial weights (latency does not depend on the
   values of dense weights; the source string says so).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from deepmp_edge.core.dmp import DMPConfig
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.io.zoo import load_golden

from deepmp_edge.export.losses import dmp_map, promp_map
from deepmp_edge.export.models import Autoencoder, ZooGraph, build_head
from deepmp_edge.export.zoo_build import CHECKPOINT_DIR, checkpoint_graph

__all__ = ["torch_module", "time_eager", "max_abs_difference"]


def _architecture(card: dict) -> ZooGraph:
    model, task = card["model"], card["task"]
    if model == "ddmp":
        dmp = DMPConfig.from_dict(card["dmp"])
        n = dmp.n_params
        head = build_head(model, task, n, np.zeros(n), np.ones(n))
        tmap = dmp_map(dmp)
    else:
        promp = ProMPConfig.from_dict(card["promp"])
        n = promp.n_weights
        head = build_head(model, task, n, np.zeros(n))
        tmap = promp_map(promp)
    return ZooGraph(Autoencoder(), head, tmap).eval()


def _from_initializers(graph: ZooGraph, onnx_path: Path) -> tuple[int, int]:
    """Load matching ONNX initializers into ``graph``; returns (matched, total) state entries."""
    import onnx
    from onnx import numpy_helper

    inits = {i.name: i for i in onnx.load(str(onnx_path)).graph.initializer}
    state = graph.state_dict()
    new, matched = {}, 0
    for key, value in state.items():
        for cand in (key, f"inner.{key}", key.replace(".", "_"), f"inner_{key}".replace(".", "_")):
            if cand in inits:
                arr = numpy_helper.to_array(inits[cand])
                if tuple(arr.shape) == tuple(value.shape):
                    new[key] = torch.from_numpy(arr.copy()).to(value.dtype)
                    matched += 1
                    break
    if matched == len(state):
        graph.load_state_dict(new)
    return matched, len(state)


def torch_module(model_id: str, card: dict, zoo_dir: str | Path, checkpoint_dir: str | Path | None = None) -> tuple[ZooGraph, str]:
    """The torch :class:`ZooGraph` of a zoo model (eval mode) and where its weights came from."""
    ck = Path(checkpoint_dir or CHECKPOINT_DIR) / f"{model_id}.pt"
    why = "no checkpoint"
    if ck.is_file():
        try:
            graph = checkpoint_graph(ck)
            if _matches_golden(graph, card, zoo_dir):
                return graph, f"checkpoint {ck}"
            why = f"checkpoint {ck.name} is another model than this zoo's (its golden outputs differ)"
        except Exception as exc:  # a checkpoint of an older architecture: fall back, say why
            why = f"checkpoint {ck.name} does not fit the current architecture ({type(exc).__name__})"
    graph = _architecture(card)
    try:
        matched, total = _from_initializers(graph, Path(zoo_dir) / card["file"])
    except ImportError:
        matched, total = 0, len(graph.state_dict())
    if matched == total:
        return graph.eval(), f"ONNX initializers loaded into the torch architecture ({why})"
    return graph.eval(), (f"same architecture with initial weights: {why} and only {matched}/{total} "
                          "ONNX initializers map onto the state_dict (latency does not depend on weight values)")


def _matches_golden(graph: ZooGraph, card: dict, zoo_dir: str | Path, tol: float = 1e-4) -> bool:
    """Whether ``graph`` reproduces the card's golden outputs (a checkpoint of this very model;
    a checkpoint of another build, e.g. a test zoo's, with other input widths or weights, does not)."""
    inputs, outputs = load_golden(card, zoo_dir)
    with torch.inference_mode():
        outs = graph(*_args(graph, inputs))
    for name, o in zip(graph.output_names, outs):
        if name in outputs and not np.allclose(o.numpy(), outputs[name], atol=tol, rtol=tol):
            return False
    return True


def _args(graph: ZooGraph, feeds: dict[str, np.ndarray]) -> list[torch.Tensor]:
    return [torch.from_numpy(np.ascontiguousarray(feeds[n], dtype=np.float32)) for n in graph.input_names]


def time_eager(graph: ZooGraph, feeds: dict[str, np.ndarray], threads: int, runs: int, warmup: int) -> list[float]:
    """Durations (s) of ``runs`` eager forward passes in inference mode with ``threads`` intra-op threads."""
    torch.set_num_threads(int(threads))
    args = _args(graph, feeds)
    graph.eval()
    out = []
    with torch.inference_mode():
        for _ in range(warmup):
            graph(*args)
        for _ in range(runs):
            t0 = time.perf_counter()
            graph(*args)
            out.append(time.perf_counter() - t0)
    return out


def max_abs_difference(graph: ZooGraph, feeds: dict[str, np.ndarray], ort_outputs: dict[str, np.ndarray]) -> float:
    """Largest |torch - onnxruntime| over the outputs both have (evidence of the same weights)."""
    with torch.inference_mode():
        outs = graph(*_args(graph, feeds))
    worst = 0.0
    for name, o in zip(graph.output_names, outs):
        if name in ort_outputs:
            worst = max(worst, float(np.max(np.abs(o.numpy().astype(np.float64) - ort_outputs[name]))))
    return worst
