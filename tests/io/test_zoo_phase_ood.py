"""The runtime graphs' second rewrite (``io.zoo_runtime.phase_space_ood``): the autoencoder's OOD
score computed in the polyphase layout (``SpaceToDepth`` of the image instead of
``DepthToSpace`` of the reconstruction).

- exact on a small graph built here (random weights, random images, batch 3), one ReduceMean
  instead of the chain, no DepthToSpace left, the input model unchanged;
- a real change: with the image's permutation undone (SpaceToDepth replaced by identity-shaped
  wrong order) the score differs;
- left alone where it would not be exact: the interleaved reconstruction read by another node,
  a Sub that broadcasts, another exponent, a reduction that keeps an axis;
- the committed zoo's runtime graphs carry it and give the model file's outputs (<= 1e-5).
"""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from deepmp_edge.io.zoo import ZOO_DIR, load_golden, load_manifest, runtime_record, session_options  # noqa: E402
from deepmp_edge.io.zoo_runtime import phase_space_ood  # noqa: E402


def _ood_graph(seed: int, *, extra_reader: bool = False, broadcast: bool = False, exponent: float = 2.0,
               chain: bool = True, keep_axis: bool = False):
    """image (B, 3, 16, 16) -> Conv 3x3 (3 -> 12) at 8x8 -> DepthToSpace -> Sigmoid -> Sub(., image)
    -> Pow -> ReduceMean over 3, 2, 1 (or one node over 1-3): the zoo's OOD tail in small."""
    rng = np.random.default_rng(seed)
    inits = [numpy_helper.from_array(rng.standard_normal((12, 3, 3, 3)).astype(np.float32), "w"),
             numpy_helper.from_array(np.array(exponent, np.float32), "two"),
             numpy_helper.from_array(np.array([1, 2, 2], np.int64), "pool")]
    nodes = [helper.make_node("MaxPool", ["image"], ["small"], kernel_shape=[2, 2], strides=[2, 2]),
             helper.make_node("Conv", ["small", "w"], ["phases"], name="conv", kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
             helper.make_node("DepthToSpace", ["phases"], ["rec_raw"], name="d2s", blocksize=2, mode="DCR"),
             helper.make_node("Sigmoid", ["rec_raw"], ["rec"], name="sig")]
    ref = "image"
    if broadcast:
        inits.append(numpy_helper.from_array(rng.random((1, 3, 1, 16)).astype(np.float32), "row"))
        ref = "row"
    nodes += [helper.make_node("Sub", ["rec", ref], ["d"], name="sub"), helper.make_node("Pow", ["d", "two"], ["sq"], name="pow")]
    if chain:
        for k, ax in enumerate((3, 2, 1)):
            inits.append(numpy_helper.from_array(np.array([ax], np.int64), f"ax{k}"))
            src = "sq" if k == 0 else f"m{k - 1}"
            nodes.append(helper.make_node("ReduceMean", [src, f"ax{k}"], ["score" if k == 2 else f"m{k}"], keepdims=0))
    else:
        inits.append(numpy_helper.from_array(np.array([1, 2] if keep_axis else [1, 2, 3], np.int64), "axes"))
        nodes.append(helper.make_node("ReduceMean", ["sq", "axes"], ["score"], keepdims=0))
    outputs = [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["batch"] if not keep_axis else ["batch", 16])]
    if extra_reader:
        outputs.append(helper.make_tensor_value_info("rec_raw", TensorProto.FLOAT, ["batch", 3, 16, 16]))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 16, 16])], outputs, inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])


def _run(model, x):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"image": x})


@pytest.mark.parametrize("seed,chain", [(0, True), (1, True), (2, False)])
def test_phase_space_score_is_the_same_score(seed, chain):
    model = _ood_graph(seed, chain=chain)
    new, done = phase_space_ood(model)
    assert done == ["d2s"]
    ops = [n.op_type for n in new.graph.node]
    assert "DepthToSpace" not in ops and ops.count("SpaceToDepth") == 1 and ops.count("ReduceMean") == 1
    assert [n.op_type for n in model.graph.node].count("DepthToSpace") == 1  # the input model is unchanged
    x = np.random.default_rng(seed + 10).random((3, 3, 16, 16), dtype=np.float32)
    a, b = _run(model, x)[0], _run(new, x)[0]
    assert a.shape == b.shape == (3,)
    assert float(np.max(np.abs(a - b))) <= 1e-6 * float(np.max(a))
    assert np.ptp(a) > 1e-4  # the score moves with the image: the comparison can see a wrong rewrite

    # a real change: the image compared in the wrong (un-permuted) order gives another score
    wrong = onnx.ModelProto()
    wrong.CopyFrom(new)
    s2d = next(n for n in wrong.graph.node if n.op_type == "SpaceToDepth")
    wrong.graph.initializer.append(numpy_helper.from_array(np.array([0, 12, 8, 8], np.int64), "flat"))
    s2d.CopyFrom(helper.make_node("Reshape", [s2d.input[0], "flat"], list(s2d.output), name=s2d.name))
    c = _run(wrong, x)[0]
    assert float(np.max(np.abs(a - c))) > 1e-3 * float(np.max(a))


@pytest.mark.parametrize("kw", [dict(extra_reader=True), dict(broadcast=True), dict(exponent=3.0),
                                dict(chain=False, keep_axis=True)])
def test_left_alone_where_it_would_not_be_exact(kw):
    model = _ood_graph(4, **kw)
    new, done = phase_space_ood(model)
    assert done == []
    assert [n.op_type for n in new.graph.node] == [n.op_type for n in model.graph.node]


def test_committed_runtime_graphs_score_in_the_phase_layout():
    if not (ZOO_DIR / "manifest.json").is_file():
        pytest.skip("the committed zoo is not built")
    manifest = load_manifest(ZOO_DIR)
    mid = "cnn_residual-rtp"
    rec = runtime_record(mid, manifest)
    assert rec is not None and any(r.startswith("phase_space_ood") for r in rec["rewrites"])
    ops = [n.op_type for n in onnx.load(str(ZOO_DIR / rec["file"])).graph.node]
    assert "DepthToSpace" not in ops and "SpaceToDepth" in ops
    card = manifest["models"][mid]
    golden, _ = load_golden(card, ZOO_DIR)
    x = np.concatenate([golden["image"].astype(np.float32), np.random.default_rng(7).random((2, 3, 256, 256), dtype=np.float32)])
    a = ort.InferenceSession(str(ZOO_DIR / card["file"]), session_options(1), providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(str(ZOO_DIR / rec["file"]), session_options(1), providers=["CPUExecutionProvider"])
    names = [o.name for o in a.get_outputs()]
    for name, u, v in zip(names, a.run(names, {"image": x}), b.run(names, {"image": x})):
        assert u.shape == v.shape and float(np.max(np.abs(u.astype(np.float64) - v))) <= 1e-5, name
