"""The quantisation study's graph tooling (``bench/quantize.py``), on a small graph built here:

- ``quantize_static_qdq(only=...)`` quantises exactly the named convolutions (onnxruntime then
  runs them as QLinearConv, the rest as float Conv: read from its own profile);
- ``op_profile`` reports the optimised graph's kernels (QLinearConv after QDQ fusion, Conv in fp32);
- ``drop_outputs`` removes an output and every node only it needed, the other outputs unchanged;
- ``raw_contact_shift`` is 0 for the same graph and grows with a perturbed head.

No timing assertions (speed is measured by ``python -m deepmp_edge.bench.quantize_study``).
"""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from deepmp_edge.bench.quantize import drop_outputs, op_profile, quantize_static_qdq, raw_contact_shift  # noqa: E402


def _graph(path, head_scale: float = 0.01, seed: int = 0):
    """image (B, 3, 16, 16) -> enc conv (8) -> Relu -> [head: pool, Gemm -> trajectory (B, 2, 7)]
    and [decoder: conv (3) -> Sigmoid -> Sub image -> squared mean -> ood_score (B,)]."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    inits = [numpy_helper.from_array((rng.standard_normal((8, 3, 3, 3)) * 0.3).astype(f32), "we"),
             numpy_helper.from_array(np.zeros(8, f32), "be"),
             numpy_helper.from_array((rng.standard_normal((3, 8, 3, 3)) * 0.3).astype(f32), "wd"),
             numpy_helper.from_array(np.zeros(3, f32), "bd"),
             numpy_helper.from_array((rng.standard_normal((14, 8)) * head_scale).astype(f32), "wh"),
             numpy_helper.from_array(np.zeros(14, f32), "bh"),
             numpy_helper.from_array(np.array([0, 2, 7], np.int64), "shape"),
             numpy_helper.from_array(np.array([1, 2, 3], np.int64), "axes")]
    nodes = [helper.make_node("Conv", ["image", "we", "be"], ["e"], name="enc", pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["e"], ["er"], name="enc_relu"),
             helper.make_node("GlobalAveragePool", ["er"], ["gp"]),
             helper.make_node("Flatten", ["gp"], ["fl"]),
             helper.make_node("Gemm", ["fl", "wh", "bh"], ["h"], name="head", transB=1),
             helper.make_node("Reshape", ["h", "shape"], ["trajectory"]),
             helper.make_node("Conv", ["er", "wd", "bd"], ["d"], name="dec", pads=[1, 1, 1, 1]),
             helper.make_node("Sigmoid", ["d"], ["rec"]),
             helper.make_node("Sub", ["rec", "image"], ["diff"]),
             helper.make_node("Mul", ["diff", "diff"], ["sq"]),
             helper.make_node("ReduceMean", ["sq", "axes"], ["ood_score"], keepdims=0)]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 16, 16])],
                          [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["batch", 2, 7]),
                           helper.make_tensor_value_info("ood_score", TensorProto.FLOAT, ["batch"])], inits)
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 20)]), str(path))
    return path


@pytest.fixture()
def images():
    return np.random.default_rng(1).random((6, 3, 16, 16), dtype=np.float32)


def test_only_the_named_convs_are_quantised(tmp_path, images):
    src = _graph(tmp_path / "m.onnx")
    dst = tmp_path / "q.onnx"
    info = quantize_static_qdq(src, dst, images, op_types=("Conv", "Relu"), only=("dec",), exclude_last=False)
    assert "enc" in info["excluded"] and "dec" not in info["excluded"]
    prof = op_profile(dst, {"image": images[:1]}, runs=3, skip=1)
    assert prof["by_op"]["QLinearConv"]["nodes"] == 1  # the decoder conv, QDQ pairs fused by onnxruntime
    assert any(op.startswith("Conv") or op == "FusedConv" for op in prof["by_op"])  # the encoder stays float
    fp = op_profile(src, {"image": images[:1]}, runs=3, skip=1)
    assert "QLinearConv" not in fp["by_op"] and fp["total_us"] > 0
    both = quantize_static_qdq(src, tmp_path / "q2.onnx", images, op_types=("Conv", "Relu"), exclude_last=False)
    assert op_profile(tmp_path / "q2.onnx", {"image": images[:1]}, runs=3, skip=1)["by_op"]["QLinearConv"]["nodes"] == 2
    assert "enc" not in both["excluded"]


def test_drop_outputs_removes_what_only_that_output_needed(tmp_path, images):
    import onnxruntime as ort

    src = _graph(tmp_path / "m.onnx")
    dst = tmp_path / "no_dec.onnx"
    info = drop_outputs(src, dst, ("ood_score",))
    assert info["outputs"] == ["trajectory"]
    ops = [n.op_type for n in onnx.load(str(dst)).graph.node]
    assert ops.count("Conv") == 1 and "Sigmoid" not in ops and "ReduceMean" not in ops
    a = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"]).run(["trajectory"], {"image": images})[0]
    b = ort.InferenceSession(str(dst), providers=["CPUExecutionProvider"]).run(None, {"image": images})[0]
    assert np.array_equal(a, b)


def test_raw_contact_shift_is_zero_for_the_same_graph_and_grows_with_the_head(tmp_path, images):
    src = _graph(tmp_path / "m.onnx")
    same = raw_contact_shift(src, src, images)
    assert same["max"] == 0.0 and same["frames"] == 6 and same["ood_rel_max"] == 0.0
    small = raw_contact_shift(src, _graph(tmp_path / "m2.onnx", head_scale=0.02), images)
    large = raw_contact_shift(src, _graph(tmp_path / "m3.onnx", head_scale=0.2), images)
    assert 0 < small["p50"] < large["p50"]
    assert small["ood_rel_max"] == 0.0  # the decoder is the same in all three


def test_the_study_page_keeps_its_hand_written_findings(tmp_path):
    from deepmp_edge.bench.quantize_study import _write_block

    page = tmp_path / "quantize.md"
    page.write_text("# title\n\nfindings by hand\n\n")
    _write_block(page, "quantize-study", ["<!-- quantize-study:begin x -->", "run 1", "<!-- quantize-study:end -->", ""])
    _write_block(page, "model-path-targets", ["<!-- model-path-targets:begin -->", "t 1", "<!-- model-path-targets:end -->", ""])
    _write_block(page, "quantize-study", ["<!-- quantize-study:begin x -->", "run 2", "<!-- quantize-study:end -->", ""])
    text = page.read_text()
    assert text.startswith("# title\n\nfindings by hand\n")
    assert "run 2" in text and "run 1" not in text and "t 1" in text
    assert text.count("quantize-study:begin") == 1 and text.index("run 2") < text.index("t 1")
