"""The model path of issue 12: the tuned onnxruntime session and the zoo's runtime graphs.

- the tuned session (``io.zoo.session_options``) gives the default session's outputs (<= 1e-5);
- the polyphase rewrite (``io.zoo_runtime``) of a nearest-2x-Resize -> 3x3 Conv is exact: checked
  against the unrewritten graph on random weights and inputs, on a small graph built here;
- a runtime graph is trusted like the model: sha-checked (a flipped byte is TamperedModelError),
  used only while built from the card's own file (a stale record falls back), named in the
  signed manifest (an unsigned change is refused).

No timing here: speed is measured by ``bench latency`` (``bench/ort_options.py``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from deepmp_edge.io.zoo import (
    ZOO_DIR,
    TamperedModelError,
    UntrustedZooError,
    load_golden,
    load_manifest,
    load_model,
    runtime_record,
    session_options,
    verify_model,
)

ort = pytest.importorskip("onnxruntime")

MODEL = "cnn_residual-rtp"


def _committed_card() -> dict:
    if not (ZOO_DIR / "manifest.json").is_file():
        pytest.skip("the committed zoo is not built")
    return load_manifest(ZOO_DIR)["models"][MODEL]


def _inputs(card: dict, zoo: Path) -> dict:
    golden, _ = load_golden(card, zoo)
    rng = np.random.default_rng(3)
    rand = rng.random((2, 3, 256, 256), dtype=np.float32)
    return {"image": np.concatenate([golden["image"].astype(np.float32), rand])}


def test_tuned_session_gives_the_default_sessions_outputs():
    card = _committed_card()
    feed = _inputs(card, ZOO_DIR)
    path = str(ZOO_DIR / card["file"])
    default = ort.InferenceSession(path, providers=["CPUExecutionProvider"])  # onnxruntime's own defaults
    names = [o.name for o in default.get_outputs()]
    ref = default.run(names, feed)
    for threads in (1, 2):
        tuned = ort.InferenceSession(path, session_options(threads), providers=["CPUExecutionProvider"])
        zm = load_model(MODEL, ZOO_DIR, threads=threads)  # the runtime graph where the card has one
        for got in (tuned.run(names, feed), zm.session.run(names, feed)):
            for name, a, b in zip(names, ref, got):
                assert a.shape == b.shape
                assert float(np.max(np.abs(a.astype(np.float64) - b))) <= 1e-5, (threads, name)
    # the OOD score depends on the rewritten decoder: it moves with the image, so the check above sees it
    assert np.ptp(ref[names.index("ood_score")]) > 1e-3


def _upsample_conv_graph(cin: int, couts: tuple[int, ...], seed: int):
    """image (1, cin, 16, 16) -> Resize nearest x2 -> Conv 3x3 (cout) -> Sigmoid, one branch per cout."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    inits = [numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales")]
    nodes, outputs = [], []
    for k, co in enumerate(couts):
        inits += [numpy_helper.from_array(rng.standard_normal((co, cin, 3, 3)).astype(np.float32), f"w{k}"),
                  numpy_helper.from_array(rng.standard_normal(co).astype(np.float32), f"b{k}")]
        nodes += [helper.make_node("Resize", ["image", "", "scales"], [f"up{k}"], name=f"resize{k}", mode="nearest",
                                   coordinate_transformation_mode="asymmetric", nearest_mode="floor"),
                  helper.make_node("Conv", [f"up{k}", f"w{k}", f"b{k}"], [f"c{k}"], name=f"conv{k}", kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
                  helper.make_node("Sigmoid", [f"c{k}"], [f"y{k}"], name=f"sig{k}")]
        outputs.append(helper.make_tensor_value_info(f"y{k}", TensorProto.FLOAT, [1, co, 32, 32]))
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, cin, 16, 16])], outputs, inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])


@pytest.mark.parametrize("seed", [0, 1])
def test_polyphase_rewrite_is_the_same_convolution(seed):
    from deepmp_edge.io.zoo_runtime import polyphase_upsample_conv

    model = _upsample_conv_graph(5, (3, 8, 6), seed)
    new, done = polyphase_upsample_conv(model)
    assert done == ["conv0", "conv2"]  # 8 output channels: already NCHWc-friendly, left alone
    assert sum(n.op_type == "Resize" for n in new.graph.node) == 1 and sum(n.op_type == "DepthToSpace" for n in new.graph.node) == 2
    assert sum(n.op_type == "Resize" for n in model.graph.node) == 3  # the input model is unchanged
    x = {"image": np.random.default_rng(seed + 10).standard_normal((1, 5, 16, 16)).astype(np.float32)}
    a = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)
    b = ort.InferenceSession(new.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)
    for u, v in zip(a, b):
        assert u.shape == v.shape and float(np.max(np.abs(u - v))) <= 1e-5
    # the rewrite is a real change of the graph: with one phase's kernel zeroed the outputs differ
    w = next(i for i in new.graph.initializer if i.name.endswith("_polyphase_w"))
    from onnx import numpy_helper

    arr = numpy_helper.to_array(w).copy()
    arr[: arr.shape[0] // 4] = 0
    w.CopyFrom(numpy_helper.from_array(arr, w.name))
    c = ort.InferenceSession(new.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)
    assert float(np.max(np.abs(a[0] - c[0]))) > 1e-2


def test_phase_kernel_matches_a_direct_numpy_convolution():
    from deepmp_edge.io.zoo_runtime import phase_kernel

    rng = np.random.default_rng(5)
    w = rng.standard_normal((2, 3, 3, 3))
    x = rng.standard_normal((3, 6, 7))
    up = np.repeat(np.repeat(x, 2, 1), 2, 2)

    def conv(img, k):  # 3x3, pad 1, stride 1, cross-correlation like ONNX
        p = np.pad(img, ((0, 0), (1, 1), (1, 1)))
        h, wd = img.shape[1:]
        return np.stack([sum((k[o, :, i, j, None, None] * p[:, i:i + h, j:j + wd]).sum(0) for i in range(3) for j in range(3))
                         for o in range(k.shape[0])])

    ref = conv(up, w)
    ph = conv(x, phase_kernel(w).astype(np.float64))  # (4 * 2, 6, 7)
    got = np.empty_like(ref)
    for a in (0, 1):
        for b in (0, 1):
            p = 2 * a + b
            got[:, a::2, b::2] = ph[p * 2:(p + 1) * 2]
    assert np.max(np.abs(got - ref)) < 1e-5


@pytest.fixture
def runtime_zoo(tmp_path) -> Path:
    card = _committed_card()
    if runtime_record(MODEL, load_manifest(ZOO_DIR)) is None:
        pytest.skip("the committed zoo has no runtime graph for " + MODEL)
    dst = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, dst, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    return dst


def test_the_committed_runtime_graph_is_used_and_verifies(runtime_zoo):
    zm = load_model(MODEL, runtime_zoo)
    assert zm.graph == "runtime" and zm.path.name == runtime_record(MODEL, load_manifest(runtime_zoo))["file"]
    assert load_model(MODEL, runtime_zoo, runtime=False).graph == "file"
    res = verify_model(MODEL, runtime_zoo)
    assert res.ok, res.message


def _flip_middle_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_the_runtime_graph_is_caught(runtime_zoo):
    _flip_middle_byte(runtime_zoo / load_manifest(runtime_zoo)["runtime_graphs"][MODEL]["file"])
    with pytest.raises(TamperedModelError):
        load_model(MODEL, runtime_zoo)
    assert not verify_model(MODEL, runtime_zoo).ok
    assert load_model(MODEL, runtime_zoo, runtime=False).graph == "file"  # the model's own file is untouched


def test_a_flipped_byte_in_the_model_file_is_caught_while_the_runtime_graph_runs(runtime_zoo):
    _flip_middle_byte(runtime_zoo / load_manifest(runtime_zoo)["models"][MODEL]["file"])
    with pytest.raises(TamperedModelError):
        load_model(MODEL, runtime_zoo)
    assert not verify_model(MODEL, runtime_zoo).ok


def test_a_stale_runtime_record_falls_back_to_the_model_file(runtime_zoo, lab_zoo_key):
    from deepmp_edge.io.signing import sign_manifest

    manifest = json.loads((runtime_zoo / "manifest.json").read_text())
    manifest["runtime_graphs"][MODEL]["source_sha256"] = "0" * 64  # built from another (older) model file
    (runtime_zoo / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UntrustedZooError):  # an unsigned change is refused before anything is used
        load_model(MODEL, runtime_zoo)
    sign_manifest(runtime_zoo, lab_zoo_key)
    zm = load_model(MODEL, runtime_zoo)
    assert zm.graph == "file" and zm.path.name == zm.card["file"]
    assert verify_model(MODEL, runtime_zoo).ok


def test_build_runtime_graphs_records_only_its_entry(runtime_zoo, lab_zoo_key):
    pytest.importorskip("onnx")
    from deepmp_edge.io.signing import sign_manifest
    from deepmp_edge.io.zoo_runtime import build_runtime_graphs

    before = json.loads((runtime_zoo / "manifest.json").read_text())
    before.pop("runtime_graphs")
    (runtime_zoo / "manifest.json").write_text(json.dumps(before))
    (runtime_zoo / f"{MODEL}.runtime.onnx").unlink()
    recs = build_runtime_graphs(runtime_zoo, [MODEL])
    assert recs[MODEL]["rewrites"] and recs[MODEL]["max_abs_vs_source"] <= 1e-5
    after = json.loads((runtime_zoo / "manifest.json").read_text())
    assert after["models"] == before["models"] and list(after["runtime_graphs"]) == [MODEL]
    sign_manifest(runtime_zoo, lab_zoo_key)
    assert load_model(MODEL, runtime_zoo).graph == "runtime" and verify_model(MODEL, runtime_zoo).ok
