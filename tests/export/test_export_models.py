"""Networks, losses and the training loop of the model zoo, on synthetic tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepmp_edge.core.dmp import DMPConfig, rollout
from deepmp_edge.core.promp import ProMPConfig, weights_to_trajectory
from deepmp_edge.core.robot import HOME
from deepmp_edge.export.losses import dmp_map, promp_map, trajectory_rmse
from deepmp_edge.export.models import Autoencoder, ZooGraph, build_head
from deepmp_edge.export.train import TrainConfig, evaluate, train

torch.set_num_threads(2)


def test_promp_map_equals_numpy_weights_to_trajectory():
    cfg = ProMPConfig.for_task("rtp")
    w = np.random.default_rng(0).normal(size=(4, cfg.n_weights))
    got = promp_map(cfg)(torch.as_tensor(w, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, weights_to_trajectory(w, cfg), atol=1e-5)


def test_dmp_map_equals_numpy_rollout():
    cfg = DMPConfig()
    rng = np.random.default_rng(1)
    y0, g, w = rng.normal(size=(3, 7)), rng.normal(size=(3, 7)), rng.normal(scale=20, size=(3, 7, cfg.n_basis))
    params = np.concatenate([g, w.reshape(3, -1)], axis=1)
    got = dmp_map(cfg)(torch.as_tensor(y0, dtype=torch.float32), torch.as_tensor(params, dtype=torch.float32))
    np.testing.assert_allclose(got.numpy(), rollout(y0, g, w, cfg), atol=1e-4)


def test_trajectory_rmse_is_the_root_mean_square():
    a = torch.zeros(2, 150, 7)
    b = torch.full((2, 150, 7), 0.3)
    assert float(trajectory_rmse(a, b)) == pytest.approx(0.3, rel=1e-5)


def test_autoencoder_shapes_and_loss_falls():
    torch.manual_seed(0)
    ae = Autoencoder()
    assert 3000 < sum(p.numel() for p in ae.parameters()) < 5000  # about 3.7 k as the reference
    z, rec = ae(torch.rand(2, 3, 256, 256))
    assert z.shape == (2, 3, 32, 32) and rec.shape == (2, 3, 256, 256)
    # fully convolutional: train on small blocky images (as scenes are) to keep the test fast
    x = torch.rand(6, 3, 8, 8).repeat_interleave(8, dim=2).repeat_interleave(8, dim=3)  # [6, 3, 64, 64]
    data = {"image": x}

    def loss(m, b):
        return ((m(b["image"])[1] - b["image"]) ** 2).mean()

    before = evaluate(ae, loss, data)
    train(ae, loss, data, data, TrainConfig(epochs=30, batch=2, lr=1e-2, patience=100))
    assert evaluate(ae, loss, data) < 0.8 * before


def _synthetic(task: str, model: str, n: int = 32, seed: int = 0):
    """Features, inputs and trajectories that depend on the features (so a head can learn them)."""
    rng = np.random.default_rng(seed)
    cfg = ProMPConfig.for_task(task)
    dcfg = DMPConfig()
    z = rng.uniform(0, 1, size=(n, 3, 32, 32)).astype(np.float32)
    points = rng.uniform(0.2, 0.7, size=(n, 128, 3)).astype(np.float32)
    target = rng.uniform(0, 1, size=(n, 2)).astype(np.float32)
    code = z.reshape(n, -1)[:, :7] - 0.5 + (points.mean(axis=1)[:, :1] - 0.45)
    goal = HOME + 0.3 + 0.4 * code  # [n, 7], away from the heads' initial mean (HOME)
    s = np.linspace(0, 1, cfg.n_samples)[None, :, None]
    truth = HOME + (goal - HOME)[:, None, :] * (3 * s**2 - 2 * s**3)  # [n, T, 7]
    mean_w = np.tile(HOME[:, None], (1, cfg.n_basis)).ravel()
    if model == "ddmp":
        mean = np.concatenate([HOME, np.zeros(7 * dcfg.n_basis)])
        head = build_head(model, task, dcfg.n_params, mean, np.ones(dcfg.n_params))
        tmap = dmp_map(dcfg)
    else:
        head = build_head(model, task, cfg.n_weights, mean_w)
        tmap = promp_map(cfg)
    graph = ZooGraph(Autoencoder(), head, tmap)
    batch = {"truth": torch.as_tensor(truth, dtype=torch.float32)}
    if head.uses_points:
        batch["points"] = torch.as_tensor(points)
    else:
        batch["z"] = torch.as_tensor(z)
    if head.uses_target:
        batch["target"] = torch.as_tensor(target)
    if head.uses_start:
        batch["start"] = torch.as_tensor(np.repeat(HOME[None], n, axis=0), dtype=torch.float32)
    return graph, batch


def _head_loss(graph, b):
    _, traj = graph.predict(b.get("z"), b.get("target"), b.get("points"), b.get("start"))
    return trajectory_rmse(traj, b["truth"])


ARCHS = [("rtp", m) for m in ("cnn", "cnn_residual", "fc", "pointnet", "ddmp")] + [("wpp", m) for m in ("cnn", "cnn_residual", "ddmp")]


@pytest.mark.parametrize("task,model", ARCHS)
def test_each_architecture_trains_and_its_loss_falls(task, model):
    torch.manual_seed(0)
    graph, batch = _synthetic(task, model)
    before = evaluate(graph, _head_loss, batch)
    res = train(graph, _head_loss, batch, batch, TrainConfig(epochs=8, batch=8, lr=3e-3, patience=100), parameters=graph.head.parameters())
    after = evaluate(graph, _head_loss, batch)
    assert after < 0.8 * before, (before, after, res.history[-1])
    assert res.best_epoch >= 1 and res.epochs_run == 8


def test_early_stopping_stops_and_restores_the_best_state():
    torch.manual_seed(0)
    graph, batch = _synthetic("rtp", "cnn_residual", n=16)
    _, val = _synthetic("rtp", "cnn_residual", n=16, seed=5)  # unrelated validation targets
    res = train(graph, _head_loss, batch, val, TrainConfig(epochs=200, batch=8, patience=3), parameters=graph.head.parameters())
    assert res.stopped == "early stopping" and res.epochs_run == res.best_epoch + 3
    assert evaluate(graph, _head_loss, val) == pytest.approx(res.best_val, rel=1e-5)


def test_training_is_seeded():
    losses = []
    for _ in range(2):
        torch.manual_seed(0)
        graph, batch = _synthetic("wpp", "cnn", n=16)
        res = train(graph, _head_loss, batch, batch, TrainConfig(epochs=3, batch=8, seed=7), parameters=graph.head.parameters())
        losses.append(res.history)
    assert losses[0] == losses[1]


def test_residual_head_starts_at_the_mean_and_fc_is_small():
    cfg = ProMPConfig.for_task("rtp")
    mean = np.linspace(-1, 1, cfg.n_weights)
    res = build_head("cnn_residual", "rtp", cfg.n_weights, mean).eval()
    out = res(torch.zeros(2, 3, 32, 32)).detach().numpy()
    assert np.abs(out - mean).max() < 0.5  # residual layer starts small around the constant mean
    fc = build_head("fc", "rtp", cfg.n_weights, mean)
    assert sum(p.numel() for p in fc.parameters()) * 4 < 4e6  # a few MB, not the reference's 150 MB
    with pytest.raises(ValueError, match="fc"):
        build_head("fc", "wpp", 70, mean)
