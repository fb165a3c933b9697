"""The floor of ``bench latency``: multiply-add FLOPs of an ONNX graph (needs the ``onnx`` package,
imported inside :func:`count_flops`: it is part of the training extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["count_flops"]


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
