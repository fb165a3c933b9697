"""Benchmarks: the pieces (FLOP count, tables, baselines) and both ``bench --quick`` commands.

The commands run against a small zoo built here with the ``onnx`` helper API (no training): a
graph with the zoo's contract (``image`` [+ ``target``] -> ``weights``, ``trajectory``,
``ood_score``) whose weights are the training split's mean plus a small linear term of a
max-pooled (3, 32, 32) "bottleneck". Results go to tmp dirs, never to benchmarks/results.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from deepmp_edge.bench import baselines as bl  # noqa: E402
from deepmp_edge.bench.flops import count_flops  # noqa: E402
from deepmp_edge.bench.tables import markdown_table, write_results  # noqa: E402
from deepmp_edge.core.paper import PAPER_TABLE1  # noqa: E402
from deepmp_edge.cli import app  # noqa: E402
from deepmp_edge.sim import load_dataset  # noqa: E402
from deepmp_edge.core.preprocess import PREPROCESS_VERSION, resize_image  # noqa: E402
from deepmp_edge.core.promp import ProMPConfig, basis_matrix  # noqa: E402
from deepmp_edge.core.splits import make_split  # noqa: E402
from deepmp_edge.io.zoo import sha256_file  # noqa: E402


# ------------------------------------------------------------------------------------------
# a tiny zoo with the real contract


def _fake_graph(path: Path, cfg: ProMPConfig, mean: np.ndarray, with_target: bool, seed: int = 0) -> None:
    """image (B,3,256,256) -> MaxPool 8 -> (B,3,32,32) -> Flatten -> Gemm -> + mean -> weights."""
    rng = np.random.default_rng(seed)
    n_w, t_len, nb = cfg.n_weights, cfg.n_samples, cfg.n_basis
    phi_t = basis_matrix(cfg).T.astype(np.float32)  # [N, T]
    inits = [
        numpy_helper.from_array((1e-3 * rng.standard_normal((3072, n_w))).astype(np.float32), "W"),
        numpy_helper.from_array(mean.astype(np.float32), "mean"),
        numpy_helper.from_array(phi_t, "phi_t"),
        numpy_helper.from_array(np.array([-1, 7, nb], np.int64), "shape_w"),
        numpy_helper.from_array(np.array([0.5], np.float32), "half"),
    ]
    nodes = [
        helper.make_node("MaxPool", ["image"], ["bottleneck"], kernel_shape=[8, 8], strides=[8, 8]),
        helper.make_node("Flatten", ["bottleneck"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "W"], ["lin"]),
        helper.make_node("Add", ["lin", "mean"], ["weights"]),
        helper.make_node("Reshape", ["weights", "shape_w"], ["w3"]),  # [B, 7, N]
        helper.make_node("MatMul", ["w3", "phi_t"], ["q_jt"]),  # [B, 7, T]
        helper.make_node("Transpose", ["q_jt"], ["trajectory"], perm=[0, 2, 1]),
        helper.make_node("Sub", ["image", "half"], ["centred"]),
        helper.make_node("Mul", ["centred", "centred"], ["sq"]),
        helper.make_node("ReduceMean", ["sq"], ["ood_score"], axes=[1, 2, 3], keepdims=0),
    ]
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 256, 256])]
    if with_target:  # the target enters with weight 0 (a real input of the graph, as in the zoo)
        inputs.append(helper.make_tensor_value_info("target", TensorProto.FLOAT, ["batch", 2]))
        inits.append(numpy_helper.from_array(np.zeros(2, np.float32), "zero2"))
        nodes[2] = helper.make_node("Gemm", ["flat", "W"], ["lin0"])
        nodes[3:3] = [
            helper.make_node("Mul", ["target", "zero2"], ["t0"]),
            helper.make_node("ReduceMean", ["t0"], ["t1"], axes=[1], keepdims=1),  # [B, 1]
            helper.make_node("Add", ["lin0", "t1"], ["lin"]),
        ]
    outputs = [
        helper.make_tensor_value_info("weights", TensorProto.FLOAT, ["batch", n_w]),
        helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["batch", t_len, 7]),
        helper.make_tensor_value_info("ood_score", TensorProto.FLOAT, ["batch"]),
    ]
    graph = helper.make_graph(nodes, "fake", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _add_model(zoo: Path, data_dir: Path, model: str, task: str) -> None:
    import onnxruntime as ort

    from deepmp_edge.core.preprocess import image_tensor, target_tensor

    cfg = ProMPConfig.for_task(task)
    ds = load_dataset(data_dir, cfg, load_depth=False)
    split = make_split("random", ds.groups, ds.paths, 0)
    mid = f"{model}-{task}"
    path = zoo / f"{mid}.onnx"
    _fake_graph(path, cfg, ds.weights[split.train].mean(axis=0), with_target=task == "wpp")
    g = split.test[:2]
    imgs = np.stack([resize_image(ds.images[i]) for i in g])
    feed = {"image": image_tensor(imgs)}
    if task == "wpp":
        feed["target"] = target_tensor(ds.targets[g])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outs = dict(zip(["weights", "trajectory", "ood_score"], sess.run(None, feed)))
    (zoo / "golden").mkdir(exist_ok=True)
    gpath = zoo / "golden" / f"{mid}.npz"
    np.savez_compressed(gpath, in_image=imgs, **({"in_target": feed["target"]} if task == "wpp" else {}), **{f"out_{k}": v for k, v in outs.items()})
    card = {
        "file": path.name, "sha256": sha256_file(path), "model": model, "task": task,
        "inputs": [{"name": k, "shape": ["batch", *v.shape[1:]], "dtype": "float32"} for k, v in feed.items()],
        "outputs": [{"name": k, "shape": ["batch", *v.shape[1:]], "dtype": "float32"} for k, v in outs.items()],
        "golden": {"file": f"golden/{gpath.name}", "sha256": sha256_file(gpath), "n": 2},
        "promp": cfg.to_dict(), "preprocess_version": PREPROCESS_VERSION,
        "ood": {"threshold": 1.0, "percentile": 99.5},
        "residual_cov": (1e-4 * np.eye(cfg.n_weights)).tolist(),
        "training": {"split": "random", "seed": 0, "dataset_seed": 0, "sizes": split.sizes(), "generator_version": ds.info.get("generator_version")},
    }
    man = zoo / "manifest.json"
    manifest = json.loads(man.read_text()) if man.is_file() else {"format": 1, "models": {}}
    manifest["models"][mid] = card
    man.write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def bench_env(tmp_path_factory, tiny_rtp_dir, tiny_wpp_dir) -> dict:
    root = tmp_path_factory.mktemp("bench")
    data = root / "data"
    data.mkdir()
    (data / "rtp-rgbd").symlink_to(tiny_rtp_dir, target_is_directory=True)
    (data / "wpp").symlink_to(tiny_wpp_dir, target_is_directory=True)
    zoo = root / "zoo"
    zoo.mkdir()
    _add_model(zoo, tiny_rtp_dir, "cnn_residual", "rtp")
    _add_model(zoo, tiny_wpp_dir, "cnn", "wpp")
    from deepmp_edge.io.signing import SIGNING_KEY_ENV, sign_manifest

    sign_manifest(zoo, os.environ[SIGNING_KEY_ENV])  # the test lab's key (conftest), trusted
    return {"root": root, "data": data, "zoo": zoo}


# ------------------------------------------------------------------------------------------
# pieces


def test_flop_count_matches_the_hand_count(tmp_path):
    # Conv 3->4, 3x3, 8x8 'same' + Gemm (256 -> 5) + MatMul (1,5)x(5,6)
    w = numpy_helper.from_array(np.zeros((4, 3, 3, 3), np.float32), "w")
    g = numpy_helper.from_array(np.zeros((256, 5), np.float32), "g")
    m = numpy_helper.from_array(np.zeros((5, 6), np.float32), "m")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
        helper.make_node("Flatten", ["c"], ["f"]),
        helper.make_node("Gemm", ["f", "g"], ["h"]),
        helper.make_node("MatMul", ["h", "m"], ["y"]),
    ]
    graph = helper.make_graph(nodes, "t", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 3, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [w, g, m])
    path = tmp_path / "t.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    res = count_flops(path)
    assert res["by_op"] == {"Conv": 2 * 4 * 64 * 27, "Gemm": 2 * 256 * 5, "MatMul": 2 * 5 * 6}
    assert res["flops"] == sum(res["by_op"].values())
    assert res["parameters"] == 4 * 27 + 256 * 5 + 30
    assert count_flops(path, batch=4)["flops"] == 4 * res["flops"]


def test_markdown_table_is_well_formed_and_rejects_ragged_rows(tmp_path):
    md = markdown_table(["a", "b"], [[1, 0.000123456], ["x|y", None]])
    lines = md.splitlines()
    assert lines[1] == "|---|---|" and all(line.count("|") == 3 for line in lines)
    assert "0.0001235" in md and "x/y" in md and "| - |" in md
    with pytest.raises(ValueError, match="rows\\[0\\]"):
        markdown_table(["a", "b"], [[1]])
    md_path, json_path = write_results(tmp_path, "r", md, {"v": float("nan"), "a": np.arange(2)})
    assert json.loads(json_path.read_text()) == {"v": None, "a": [0, 1]}
    assert md_path.read_text().endswith("\n")


def test_nearest_neighbour_copies_the_closest_training_weights():
    rng = np.random.default_rng(0)
    train = rng.standard_normal((10, 6))
    weights = rng.standard_normal((10, 56))
    test = train[[3, 7]] + 1e-3 * rng.standard_normal((2, 6))
    w, idx = bl.nearest_neighbour(train, test, weights)
    assert idx.tolist() == [3, 7]
    np.testing.assert_array_equal(w, weights[[3, 7]])
    np.testing.assert_allclose(bl.mean_promp(weights, 3), np.repeat(weights.mean(0, keepdims=True), 3, 0))


def test_bottleneck_is_read_from_the_onnx_graph(bench_env):
    path = bench_env["zoo"] / "cnn_residual-rtp.onnx"
    assert bl.find_bottleneck(onnx.load(str(path))) == "bottleneck"
    enc = bl.Encoder(path)
    assert enc.is_bottleneck and "bottleneck" in enc.kind
    img = np.random.default_rng(0).integers(0, 255, (2, 256, 256, 3), dtype=np.uint8)
    f = enc.features(img)
    stand_in = bl.Encoder(None).features(img)
    assert f.shape == stand_in.shape == (2, 3072)
    # the graph's bottleneck is an 8x8 max-pool, the stand-in an area average: both bounded by the image
    assert f.max() <= 1.0 and np.all(f >= stand_in - 1e-6)


def test_classical_pipeline_reaches_the_demonstrated_contact(tiny_rtp_dir):
    from deepmp_edge.core.camera import D435I, camera_extrinsics
    from deepmp_edge.io.inputs import read_depth
    from deepmp_edge.core.metrics import end_distances_mm

    cfg = ProMPConfig.for_task("rtp")
    ds = load_dataset(tiny_rtp_dir, cfg, load_depth=False)
    i = 0
    depth = read_depth(tiny_rtp_dir / "depth" / f"{ds.ids[i]}.npy", D435I)
    traj, nipple = bl.classical_rtp(ds.images[i], depth, D435I, camera_extrinsics(), cfg)
    np.testing.assert_allclose(traj[0], ds.resampled[i][0], atol=0.05)  # both start at HOME
    assert end_distances_mm(traj[None], ds.resampled[i][None])[0] < 15.0
    blank = np.zeros_like(depth) + float(np.median(depth[depth > 0]))  # a flat wall: no phantom
    with pytest.raises(bl.ClassicalFailure, match="detection"):
        bl.classical_rtp(ds.images[i], blank, D435I, camera_extrinsics(), cfg)


# ------------------------------------------------------------------------------------------
# the commands


def _table_rows(md: str, title: str) -> list[list[str]]:
    block = md.split(title, 1)[1]
    rows = block.split("\n\n")[2].splitlines()  # title rest, the split sentence, then the table
    assert rows and all(r.startswith("|") for r in rows)
    width = rows[0].count("|")
    assert all(r.count("|") == width for r in rows), "ragged Markdown table"
    return [[c.strip() for c in r.strip("|").split("|")] for r in rows[2:]]


def test_bench_accuracy_quick_writes_both_tables(bench_env):
    out = bench_env["root"] / "acc"
    res = CliRunner().invoke(app, ["bench", "accuracy", "--quick", "--zoo", str(bench_env["zoo"]), "--data", str(bench_env["data"]), "--out", str(out)])
    assert res.exit_code == 0, res.output
    md = (out / "accuracy.md").read_text()
    data = json.loads((out / "accuracy.json").read_text())
    assert "# Accuracy benchmark (quick)" in res.output
    rows = _table_rows(md, "## Table 1: RTP-RGBD")
    by_name = {(r[0], r[1]): r for r in rows}
    ours = by_name[("cnn_residual-rtp", "ours")]
    assert all(re.fullmatch(r"[0-9.e+-]+", c) for c in ours[2:])  # every cell a number
    paper = by_name[("CNN residual deep-MP", "paper")]
    assert float(paper[2]) == PAPER_TABLE1["cnn_residual"]["ave_mse"]["A"]
    assert {("baseline: mean ProMP", "ours"), ("baseline: nearest neighbour", "ours"), ("baseline: classical", "ours")} <= set(by_name)
    assert data["zoo"]["evaluated"] == ["cnn_residual-rtp", "cnn-wpp"]
    assert "fc-rtp" in data["zoo"]["missing"]
    tasks = {e["task"] for e in data["evaluations"]}
    assert tasks == {"rtp", "wpp"}
    for ev in data["evaluations"]:
        for name, m in ev["methods"].items():
            s = m["safety"]
            assert s["accepted"] + sum(s["reasons"].values()) == s["n"] == ev["n_test_evaluated"], name
            if m["metrics"]:
                assert m["metrics"]["overall"]["n"] == ev["n_test_evaluated"] - m["failed"]
                assert np.isfinite(m["metrics"]["overall"]["ave_mse"])
        # the fake model is the mean ProMP plus a tiny term: their errors must nearly agree
        mid = next(k for k, v in ev["methods"].items() if v["kind"] == "model")
        a = ev["methods"][mid]["metrics"]["overall"]["ave_ed_mm"]
        b = ev["methods"]["baseline:mean"]["metrics"]["overall"]["ave_ed_mm"]
        assert abs(a - b) < 0.2 * b + 5.0


def test_bench_latency_quick_writes_the_targets_and_the_floor(bench_env):
    out = bench_env["root"] / "lat"
    res = CliRunner().invoke(app, ["bench", "latency", "--quick", "--zoo", str(bench_env["zoo"]), "--out", str(out), "--runs", "5"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "latency.json").read_text())
    md = (out / "latency.md").read_text()
    assert set(data["models"]) == {"cnn_residual-rtp", "cnn-wpp"}
    for mid, r in data["models"].items():
        assert set(r["ort"]) == {"1", "2"} and all(v["p50_ms"] > 0 and v["p99_ms"] >= v["p50_ms"] for v in r["ort"].values())
        cfg = ProMPConfig.for_task(r["task"])
        assert r["flops"]["by_op"] == {"Gemm": 2 * 3072 * cfg.n_weights, "MatMul": 2 * 7 * cfg.n_basis * cfg.n_samples}
        assert "int8" in r
    cold = data["cold_plan"]
    assert cold["peak_rss_mb"] > 10 and cold["wall_s"] > 0
    assert data["imports"]["import_s"] > 0
    exam = data["warm_exam"]  # a quick run times the first thread count in process only; the tiny zoo's exam may be refused
    assert set(exam) == {"in process, 1 thread(s)"}
    (v,) = exam.values()
    assert ("error" in v) != ("wall" in v)
    if "wall" in v:
        assert v["wall"]["p50_ms"] > 0 and v["wedges"] >= 1
    assert "warm exam (plan_exam), in process, 1 thread(s)" in md and "< 2 s (issue 10)" in md
    assert data["machine"]["usable_cores"] >= 1 and data["machine"]["matmul_gflops"] > 0
    for heading in ("## Models: onnxruntime vs torch eager", "## int8 dynamic quantisation", "## Pipeline"):
        assert heading in md
    assert "< 50 ms p50" in md and "< 3 s" in md and "< 400 MB" in md
