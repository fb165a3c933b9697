"""The RTP keypoint architecture (issue 11): CoordConv + soft-argmax keypoints beside the paper's trunk."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from deepmp_edge.core.promp import ProMPConfig  # noqa: E402
from deepmp_edge.export.fit import KEYPOINT_CELL, _head_loss_fn  # noqa: E402
from deepmp_edge.export.losses import promp_map  # noqa: E402
from deepmp_edge.export.models import Autoencoder, KeypointTrunk, ZooGraph, build_head  # noqa: E402
from deepmp_edge.export.onnx_export import export_graph, parity, parity_ok  # noqa: E402


def _blob(uv256: tuple[float, float], size: int = 32) -> torch.Tensor:
    """A bottleneck (1, 3, 32, 32) with a sharp bright blob in channel 0 at the cell of pixel uv256."""
    z = torch.zeros(1, 3, size, size)
    j, i = int(uv256[0] // 8), int(uv256[1] // 8)
    z[0, 0, i, j] = 1.0
    return z


def test_soft_argmax_finds_a_blob_at_the_pixel_it_covers():
    kt = KeypointTrunk(1)
    kt.net = nn.Identity()
    kt.heat = nn.Conv2d(5, 1, 1, bias=False)  # heatmap = 60 x channel 0
    with torch.no_grad():
        kt.heat.weight.zero_()
        kt.heat.weight[0, 0] = 60.0
    for uv in ((20.0, 200.0), (131.0, 77.0), (250.0, 3.0)):
        kp = kt.keypoints(_blob(uv))[0, 0].detach().numpy()
        centre = (np.floor(np.asarray(uv) / 8) * 8 + 3.5)  # the cell's centre pixel
        np.testing.assert_allclose(kp, KeypointTrunk.pixel_to_grid(centre), atol=1e-4)
    np.testing.assert_allclose(KeypointTrunk.pixel_to_grid([3.5, 251.5]), [-1.0, 1.0])


def test_auxiliary_loss_teaches_the_keypoint_where_the_blob_is():
    """With only the auxiliary term, 150 Adam steps on random blobs bring keypoint 0 from the image
    centre to within a cell of each blob (held-out blobs too)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    uv = rng.uniform(16, 240, (96, 2))
    z = torch.cat([_blob(tuple(p)) for p in uv]) + 0.05 * torch.rand(96, 3, 32, 32)
    lab = torch.as_tensor(KeypointTrunk.pixel_to_grid(np.floor(uv / 8) * 8 + 3.5), dtype=torch.float32)
    kt = KeypointTrunk(2, width=8)
    opt = torch.optim.Adam(kt.parameters(), lr=1e-2)

    def err(idx: slice) -> float:
        with torch.no_grad():
            return float((kt.keypoints(z[idx])[:, 0] - lab[idx]).norm(dim=-1).median()) / KEYPOINT_CELL

    before = err(slice(64, 96))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions: one thread is fastest on a shared machine
    try:
        for _ in range(150):
            idx = torch.randint(0, 64, (16,))
            loss = ((kt.keypoints(z[idx])[:, 0] - lab[idx]) ** 2).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    kt.eval()
    assert before > 3.0
    assert err(slice(64, 96)) < 1.0


def test_head_loss_adds_the_keypoint_term_only_when_asked():
    cfg = ProMPConfig.for_task("rtp")
    head = build_head("cnn_residual", "rtp", cfg.n_weights, np.zeros(cfg.n_weights), keypoints=2)
    graph = ZooGraph(Autoencoder(), head, promp_map(cfg)).eval()
    batch = {"z": torch.rand(4, 3, 32, 32), "truth": torch.zeros(4, cfg.n_samples, 7), "keypoint": torch.full((4, 2), 0.9)}
    plain = float(_head_loss_fn("joint", cfg.n_samples)(graph, batch))
    with_aux = float(_head_loss_fn("joint", cfg.n_samples, 2.0)(graph, batch))
    kp = head.last_keypoints[:, 0]
    expected = 2.0 * float(torch.sqrt(((kp - 0.9) ** 2).sum(-1).mean())) / KEYPOINT_CELL
    assert with_aux - plain == pytest.approx(expected, rel=1e-4)
    with pytest.raises(ValueError, match="keypoint architecture"):
        build_head("ddmp", "rtp", 182, np.zeros(182), np.ones(182), keypoints=2)


def test_keypoint_graph_exports_to_onnx_with_parity_and_rebuilds_from_its_checkpoint(tmp_path):
    from deepmp_edge.export.zoo_build import checkpoint_graph

    cfg = ProMPConfig.for_task("rtp")
    torch.manual_seed(1)
    head = build_head("cnn", "rtp", cfg.n_weights, np.zeros(cfg.n_weights), keypoints=2)
    graph = ZooGraph(Autoencoder(), head, promp_map(cfg)).eval()
    images = np.random.default_rng(2).random((2, 3, 256, 256)).astype(np.float32)
    export_graph(graph, {"image": images}, tmp_path / "m.onnx")
    worst, per, scale = parity(graph, tmp_path / "m.onnx", {"image": images})
    assert parity_ok(per, scale), per
    ck = tmp_path / "cnn-rtp.pt"
    torch.save({"model": "cnn", "task": "rtp", "promp": cfg.to_json(), "dmp": __import__("deepmp_edge.core.dmp", fromlist=["DMPConfig"]).DMPConfig().to_json(),
                "state_dict": graph.state_dict()}, ck)
    again = checkpoint_graph(ck)
    assert again.head.kp is not None and again.head.kp.n_keypoints == 2
    with torch.no_grad():
        a = graph(torch.as_tensor(images))[1]
        b = again(torch.as_tensor(images))[1]
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-6)
