"""ONNX export of every architecture: onnx.checker passes and onnxruntime equals torch."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from deepmp_edge.core.dmp import DMPConfig
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME
from deepmp_edge.export.losses import dmp_map, promp_map
from deepmp_edge.export.models import Autoencoder, ZooGraph, build_head
from deepmp_edge.export.onnx_export import PARITY_TOL, export_graph, parity, parity_ok

torch.set_num_threads(2)


def _graph(task: str, model: str) -> ZooGraph:
    torch.manual_seed(3)
    cfg = ProMPConfig.for_task(task)
    if model == "ddmp":
        d = DMPConfig()
        head = build_head(model, task, d.n_params, np.r_[HOME, np.zeros(7 * d.n_basis)], np.full(d.n_params, 5.0))
        tmap = dmp_map(d)
    else:
        head = build_head(model, task, cfg.n_weights, np.tile(HOME[:, None], (1, cfg.n_basis)).ravel())
        tmap = promp_map(cfg)
    graph = ZooGraph(Autoencoder(), head, tmap)
    # perturb BatchNorm statistics so eval-mode normalisation is exercised, not the identity
    for m in graph.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return graph.eval()


def _inputs(names: list[str], b: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    make = {
        "image": lambda: rng.uniform(0, 1, (b, 3, 256, 256)),
        "target": lambda: rng.uniform(0, 1, (b, 2)),
        "points": lambda: rng.uniform(0.2, 0.7, (b, 1024, 3)),
        "start": lambda: HOME + rng.normal(0, 0.1, (b, 7)),
    }
    return {n: make[n]().astype(np.float32) for n in names}


CASES = [("rtp", m) for m in ("cnn", "cnn_residual", "fc", "pointnet", "ddmp")] + [("wpp", "cnn_residual"), ("wpp", "ddmp")]


@pytest.mark.parametrize("task,model", CASES)
def test_export_round_trips_within_tolerance(tmp_path, task, model):
    graph = _graph(task, model)
    path = export_graph(graph, _inputs(graph.input_names, 2, 0), tmp_path / f"{model}-{task}.onnx")
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    assert [i.name for i in proto.graph.input] == graph.input_names
    assert [o.name for o in proto.graph.output] == graph.output_names
    assert not list(tmp_path.glob("*.data")), "weights must be inside the .onnx file"
    # another batch size than the example: the batch axis is dynamic
    worst, per, scale = parity(graph, path, _inputs(graph.input_names, 5, 1))
    assert per["trajectory"] <= PARITY_TOL and per["ood_score"] <= PARITY_TOL, per
    assert parity_ok(per, scale), (per, scale)
    assert set(per) == set(graph.output_names)


def test_parity_rule_is_absolute_up_to_magnitude_one_then_relative():
    assert parity_ok({"trajectory": 9e-6}, {"trajectory": 2.9})  # 9e-6 <= 1e-5 x 2.9
    assert not parity_ok({"trajectory": 2e-5}, {"trajectory": 0.5})  # small outputs: absolute 1e-5
    assert parity_ok({"dmp_params": 5e-5}, {"dmp_params": 400.0})  # one float32 ulp at 400 is 3e-5
    assert not parity_ok({"dmp_params": 5e-3}, {"dmp_params": 400.0})


def test_exported_graph_shapes_follow_the_contract(tmp_path):
    import onnxruntime as ort

    graph = _graph("wpp", "ddmp")
    path = export_graph(graph, _inputs(graph.input_names, 2, 0), tmp_path / "g.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["image", "target", "start"]
    out = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, _inputs(graph.input_names, 1, 2))))
    assert out["dmp_params"].shape == (1, 182)
    assert out["trajectory"].shape == (1, 150, 7)
    assert out["ood_score"].shape == (1,)
    start = _inputs(graph.input_names, 1, 2)["start"]
    np.testing.assert_allclose(out["trajectory"][0, 0], start[0], atol=1e-5)  # the rollout starts at `start`
