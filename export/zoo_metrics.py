"""What the card reports of an exported graph: onnxruntime outputs, parity, start-conditioned metrics.

Everything here runs the ONNX file (what the robot runs), in chunks to bound memory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from deepmp_edge.core.metrics import group_metrics
from deepmp_edge.core.promp import ProMPDistribution, condition, weights_to_trajectory
from deepmp_edge.core.splits import Split

from deepmp_edge.export.models import ZooGraph
from deepmp_edge.export.onnx_export import ort_outputs, parity
from deepmp_edge.export.prepare import TaskData

__all__ = ["io_spec", "run_ort_chunks", "parity_chunks", "start_conditioned_metrics", "inputs_of"]

def io_spec(name: str, arr: np.ndarray) -> dict:
    return {"name": name, "shape": ["batch", *map(int, arr.shape[1:])], "dtype": "float32"}


def run_ort_chunks(path: Path, inputs: dict[str, np.ndarray], chunk: int = 64) -> dict[str, np.ndarray]:
    n = len(inputs["image"])
    parts = [ort_outputs(path, {k: v[s : s + chunk] for k, v in inputs.items()}) for s in range(0, n, chunk)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def parity_chunks(graph: ZooGraph, path: Path, inputs: dict[str, np.ndarray], chunk: int = 64) -> tuple[float, dict, dict]:
    n = len(inputs["image"])
    worst, per, scale = 0.0, {}, {}
    for s in range(0, n, chunk):
        w, p, sc = parity(graph, path, {k: v[s : s + chunk] for k, v in inputs.items()})
        worst = max(worst, w)
        for k, v in p.items():
            per[k] = max(per.get(k, 0.0), v)
            scale[k] = max(scale.get(k, 0.0), sc[k])
    return worst, per, scale


def start_conditioned_metrics(onnx_path: Path, data: TaskData, split: Split) -> dict:
    """Test metrics of a ProMP model after conditioning its prediction on the start state.

    The robot knows its joint state when it plans, so the planner can condition the predicted
    weights on q(z=0) = start (:func:`deepmp_edge.core.promp.condition`) with the residual covariance
    as prior. Here that covariance comes from the validation split (not the test split it is
    evaluated on).

    Returns
    -------
    dict ``{"test": {group: {...}}, "overall": {...}, "prior": "validation residual covariance"}``
    """
    val_in = {n: v for n, v in inputs_of(data, onnx_path, split.val).items()}
    val_w = run_ort_chunks(onnx_path, val_in)["weights"].astype(np.float64)
    cov = np.cov(val_w - data.weights[split.val], rowvar=False) + 1e-8 * np.eye(data.promp.n_weights)
    test_w = run_ort_chunks(onnx_path, inputs_of(data, onnx_path, split.test))["weights"].astype(np.float64)
    cond = np.stack(
        [condition(ProMPDistribution(w, cov, data.promp), 0.0, q, obs_var=1e-8).mean for w, q in zip(test_w, data.starts[split.test].astype(np.float64))]
    )
    m = group_metrics(weights_to_trajectory(cond, data.promp), data.truth[split.test], data.groups[split.test])
    m["prior"] = "predicted weights with the validation residual covariance, conditioned on q(0) = start"
    return m


def inputs_of(data: TaskData, onnx_path: Path, idx: np.ndarray) -> dict[str, np.ndarray]:
    names = [i.name for i in ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).get_inputs()]
    src = {"image": data.images, "target": data.targets, "points": data.points, "start": data.starts}
    return {n: np.ascontiguousarray(src[n][idx], dtype=np.float32) for n in names}
