"""ONNX export of a :class:`deepmp_edge.export.models.ZooGraph`, checking, and torch/onnxruntime parity.

``torch.onnx.export`` (the dynamo exporter of torch 2.13, opset 20) with the batch axis dynamic
and the weights inside the one ``.onnx`` file (``external_data=False``). The file is checked by
``onnx.checker`` (full check, with shape inference) and run by onnxruntime on held-out inputs;
the largest absolute difference from torch over every output is the parity number of the card
(each output within 1e-5, relative to its magnitude where that exceeds 1: :func:`parity_ok`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from deepmp_edge.export.models import ZooGraph

__all__ = [
    "OPSET",
    "PARITY_TOL",
    "ExportError",
    "export_graph",
    "check_model",
    "torch_outputs",
    "ort_outputs",
    "parity",
    "parity_ok",
]

OPSET = 20
#: Largest absolute difference allowed between torch and onnxruntime outputs.
PARITY_TOL = 1e-5


class ExportError(RuntimeError):
    """The exported graph failed onnx.checker or disagrees with torch."""


def export_graph(graph: ZooGraph, example: dict[str, np.ndarray], path: str | Path, opset: int = OPSET) -> Path:
    """Export ``graph`` to ``path`` with a dynamic batch axis named ``batch``.

    Parameters
    ----------
    graph : ZooGraph, in eval mode
    example : dict name -> float32 array with a batch of at least 2 (inputs in graph order)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph.eval()
    names = graph.input_names
    missing = [n for n in names if n not in example]
    if missing:
        raise ExportError(f"example: missing input(s) {missing}")
    tensors = {n: torch.from_numpy(np.ascontiguousarray(example[n], dtype=np.float32)) for n in names}
    if len(tensors["image"]) < 2:
        raise ExportError("example: needs a batch of at least 2 so the batch axis stays dynamic")
    batch = torch.export.Dim("batch", min=1, max=4096)

    class _Named(torch.nn.Module):
        """Keyword inputs so the ONNX graph inputs carry the contract's names."""

        def __init__(self, inner: ZooGraph) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, image, target=None, points=None, start=None):  # noqa: ANN001
            extra = {"target": target, "points": points, "start": start}
            return self.inner(image, *[extra[n] for n in self.inner.input_names[1:]])

    module = _Named(graph).eval()
    sink = io.StringIO()
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with warnings.catch_warnings(), contextlib.redirect_stdout(sink):
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (tensors["image"],),
            kwargs={n: tensors[n] for n in names[1:]},
            f=str(path),
            input_names=names,
            output_names=graph.output_names,
            dynamic_shapes={n: {0: batch} for n in names},
            external_data=False,
            opset_version=opset,
            verbose=False,
        )
    check_model(path)
    return path


def check_model(path: str | Path) -> None:
    """Run onnx.checker (full check) on ``path``; raise :class:`ExportError` on failure."""
    import onnx

    try:
        onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    except Exception as exc:  # onnx raises several checker error types
        raise ExportError(f"{path}: onnx.checker failed: {exc}") from exc


def torch_outputs(graph: ZooGraph, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Outputs of ``graph`` (eval mode, no gradients) as float32 numpy arrays by output name."""
    graph.eval()
    args = [torch.from_numpy(np.ascontiguousarray(inputs[n], dtype=np.float32)) for n in graph.input_names]
    with torch.no_grad():
        outs = graph(*args)
    return {name: o.numpy().astype(np.float32) for name, o in zip(graph.output_names, outs)}


def ort_outputs(path: str | Path, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Outputs of the ONNX file run by onnxruntime on the CPU, by output name."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {i.name: np.ascontiguousarray(inputs[i.name], dtype=np.float32) for i in sess.get_inputs()}
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feed)))


def parity(
    graph: ZooGraph, path: str | Path, inputs: dict[str, np.ndarray]
) -> tuple[float, dict[str, float], dict[str, float]]:
    """Largest |torch - onnxruntime| over all outputs, per output, and each output's max |value|.

    Raises
    ------
    ExportError
        If an output is missing or its shape differs.
    """
    ref = torch_outputs(graph, inputs)
    got = ort_outputs(path, inputs)
    per: dict[str, float] = {}
    scale: dict[str, float] = {}
    for name, r in ref.items():
        if name not in got or got[name].shape != r.shape:
            raise ExportError(f"{path}: output {name} missing or of shape {getattr(got.get(name), 'shape', None)}, expected {r.shape}")
        per[name] = float(np.max(np.abs(got[name].astype(np.float64) - r)))
        scale[name] = float(np.max(np.abs(r)))
    return max(per.values()), per, scale


def parity_ok(per: dict[str, float], scale: dict[str, float], tol: float = PARITY_TOL) -> bool:
    """Every output within ``tol`` absolute, or ``tol`` relative to its largest magnitude above 1.

    Trajectories (rad), ProMP weights and OOD scores are O(1), so this is the plain 1e-5 max abs
    there; d-DMP forcing weights reach several hundred, where one float32 ulp exceeds 1e-5.
    """
    return all(per[k] <= tol * max(1.0, scale[k]) for k in per)
