"""The WPP end-point architecture (issue 11): an end-point output and in-graph IK steps onto it."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deepmp_edge.core.dmp import DMPConfig  # noqa: E402
from deepmp_edge.core.promp import ProMPConfig, basis_matrix  # noqa: E402
from deepmp_edge.core.robot import CONTACT_FRAME, HOME, forward_kinematics  # noqa: E402
from deepmp_edge.export.end_ik import EndIK, ramp_weights, solve3  # noqa: E402
from deepmp_edge.export.losses import TaskSpaceLoss, TaskSpaceScales, promp_map  # noqa: E402
from deepmp_edge.export.models import Autoencoder, ZooGraph, build_head  # noqa: E402
from deepmp_edge.export.onnx_export import export_graph, parity, parity_ok  # noqa: E402

CFG = ProMPConfig.for_task("wpp")


def _weights(rng: np.random.Generator, b: int) -> np.ndarray:
    """Start-relative-like weights (b, 7 N): a start near HOME plus a small motion."""
    start = HOME[None] + rng.normal(0.0, 0.1, (b, 7))
    return np.repeat(start, CFG.n_basis, axis=1) + rng.normal(0.0, 0.05, (b, CFG.n_weights))


def test_solve3_matches_a_general_solver():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(16, 3, 3, generator=g, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    b = torch.randn(16, 3, generator=g, dtype=torch.float64)
    np.testing.assert_allclose(solve3(a, b).numpy(), torch.linalg.solve(a, b).numpy(), atol=1e-10)


def test_ramp_weights_leave_the_start_and_move_the_end_by_one():
    phi = basis_matrix(CFG)
    c = ramp_weights(phi)
    assert phi[-1] @ c == pytest.approx(1.0, abs=1e-12)
    assert phi[0] @ c == pytest.approx(0.0, abs=1e-10)  # the start posture does not move


def test_ik_steps_put_the_last_contact_on_the_goal_and_keep_the_start():
    """Goals 10-20 mm off the predicted end: after 2 steps the contact is within 0.05 mm of them."""
    rng = np.random.default_rng(3)
    w = _weights(rng, 8)
    phi = basis_matrix(CFG)
    q_end = w.reshape(8, 7, -1) @ phi[-1]
    p_end = forward_kinematics(q_end, CONTACT_FRAME)[0]
    off = rng.normal(size=(8, 3))
    goal = p_end + off / np.linalg.norm(off, axis=1, keepdims=True) * rng.uniform(0.01, 0.02, (8, 1))
    out = EndIK(phi)(torch.as_tensor(w, dtype=torch.float32), torch.as_tensor(goal, dtype=torch.float32)).numpy().astype(float)
    p_new = forward_kinematics(out.reshape(8, 7, -1) @ phi[-1], CONTACT_FRAME)[0]
    assert np.linalg.norm(p_new - goal, axis=1).max() < 5e-5
    assert np.abs(out.reshape(8, 7, -1) @ phi[0] - w.reshape(8, 7, -1) @ phi[0]).max() < 1e-5


def _endpoint_graph(seed: int = 0, steps: int = 2) -> ZooGraph:
    torch.manual_seed(seed)
    head = build_head("cnn", "wpp", CFG.n_weights, np.zeros(CFG.n_weights), target_dim=27, start_mean=HOME,
                      end_ik=EndIK(basis_matrix(CFG), steps=steps), end_mean=np.array([0.5, 0.0, -0.3]), p0_mean=np.array([0.45, -0.05, 0.06]))
    return ZooGraph(Autoencoder(), head, promp_map(CFG)).eval()


def test_endpoint_head_ends_where_its_end_output_says():
    """An untrained head misses its own end point by centimetres before the IK steps; after them by
    under 2 % of that (the trained heads' misses are millimetres: the steps' first-order error)."""
    graph = _endpoint_graph()
    rng = np.random.default_rng(4)
    z = torch.rand(5, 3, 32, 32)
    target = torch.as_tensor(rng.normal(size=(5, 27)), dtype=torch.float32)
    start = torch.as_tensor(HOME[None] + rng.normal(0.0, 0.05, (5, 7)), dtype=torch.float32)
    with torch.no_grad():
        _, traj = graph.predict(z, target, None, start)
    goal = graph.head.last_goal.numpy().astype(float)
    p_end = forward_kinematics(traj[:, -1].numpy().astype(float), CONTACT_FRAME)[0]
    graph.head.end_ik.steps = 0
    with torch.no_grad():
        _, raw = graph.predict(z, target, None, start)
    graph.head.end_ik.steps = 2
    before = np.linalg.norm(forward_kinematics(raw[:, -1].numpy().astype(float), CONTACT_FRAME)[0] - goal, axis=1)
    after = np.linalg.norm(p_end - goal, axis=1)
    assert before.min() > 0.01
    assert np.all(after < 0.02 * before), (before, after)
    np.testing.assert_allclose(traj[:, 0].numpy(), raw[:, 0].numpy(), atol=1e-5)  # the start posture is the head's own


def test_endpoint_head_learns_through_the_ik_steps():
    """The task loss's gradient reaches the end output through the IK steps: 60 Adam steps on one
    batch cut the final contact error at least in half."""
    graph = _endpoint_graph(1)
    graph.head.train()
    rng = np.random.default_rng(5)
    b = 8
    z = torch.rand(b, 3, 32, 32)
    target = torch.as_tensor(rng.normal(size=(b, 27)), dtype=torch.float32)
    start_np = HOME[None] + rng.normal(0.0, 0.05, (b, 7))
    start = torch.as_tensor(start_np, dtype=torch.float32)
    phi = basis_matrix(CFG)
    truth_w = np.repeat(start_np, CFG.n_basis, axis=1) + rng.normal(0.0, 0.08, (b, CFG.n_weights))
    truth = torch.as_tensor(np.einsum("tn,bjn->btj", phi, truth_w.reshape(b, 7, -1)), dtype=torch.float32)
    crit = TaskSpaceLoss(CFG.n_samples, TaskSpaceScales())
    opt = torch.optim.Adam(graph.head.parameters(), lr=3e-3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    def end_err() -> float:
        graph.head.eval()
        with torch.no_grad():
            _, traj = graph.predict(z, target, None, start)
        graph.head.train()
        pe = forward_kinematics(traj[:, -1].numpy().astype(float), CONTACT_FRAME)[0]
        return float(np.linalg.norm(pe - forward_kinematics(truth[:, -1].numpy().astype(float), CONTACT_FRAME)[0], axis=1).mean())

    try:
        before = end_err()
        for _ in range(60):
            _, traj = graph.predict(z, target, None, start)
            loss = crit(traj, truth)
            opt.zero_grad()
            loss.backward()
            opt.step()
        after = end_err()
    finally:
        torch.set_num_threads(threads)
    assert after < 0.5 * before, (before, after)


@pytest.mark.slow
def test_endpoint_graph_exports_with_parity_and_rebuilds_from_its_checkpoint(tmp_path):
    """One IK step here: the dynamo exporter takes about 20 s per unrolled FK pass on the shared box."""
    from deepmp_edge.export.zoo_build import checkpoint_graph

    graph = _endpoint_graph(2, steps=1)
    rng = np.random.default_rng(6)
    inputs = {"image": rng.random((3, 3, 256, 256)).astype(np.float32), "target": rng.normal(size=(3, 27)).astype(np.float32),
              "start": (HOME[None] + rng.normal(0.0, 0.05, (3, 7))).astype(np.float32)}
    export_graph(graph, {k: v[:2] for k, v in inputs.items()}, tmp_path / "m.onnx")
    worst, per, scale = parity(graph, tmp_path / "m.onnx", inputs)  # another batch size: the batch axis stays dynamic
    assert parity_ok(per, scale), per
    ck = tmp_path / "cnn-wpp.pt"
    torch.save({"model": "cnn", "task": "wpp", "promp": CFG.to_json(), "dmp": DMPConfig().to_json(), "state_dict": graph.state_dict()}, ck)
    again = checkpoint_graph(ck)
    assert again.head.end_ik is not None
    with torch.no_grad():
        a = graph(*(torch.as_tensor(v) for v in inputs.values()))[1]
        b = again(*(torch.as_tensor(v) for v in inputs.values()))[1]
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-6)


def test_endpoint_needs_a_start_relative_wpp_cnn_head():
    ik = EndIK(basis_matrix(CFG))
    with pytest.raises(ValueError, match="end-point architecture"):
        build_head("cnn", "wpp", CFG.n_weights, np.zeros(CFG.n_weights), target_dim=27, end_ik=ik)
    with pytest.raises(ValueError, match="end-point architecture"):
        build_head("ddmp", "wpp", 182, np.zeros(182), np.ones(182), end_ik=ik)


def test_endpoint_loss_also_judges_the_weights_before_the_ik_steps():
    from deepmp_edge.export.fit import _head_loss_fn

    graph = _endpoint_graph(3)
    rng = np.random.default_rng(7)
    batch = {"z": torch.rand(4, 3, 32, 32), "target": torch.as_tensor(rng.normal(size=(4, 27)), dtype=torch.float32),
             "start": torch.as_tensor(HOME[None] + rng.normal(0.0, 0.05, (4, 7)), dtype=torch.float32)}
    batch["truth"] = graph.traj_map(torch.as_tensor(_weights(rng, 4), dtype=torch.float32))
    crit = TaskSpaceLoss(CFG.n_samples)
    with torch.no_grad():
        total = float(_head_loss_fn("task", CFG.n_samples)(graph, batch))
        _, traj = graph.predict(batch["z"], batch["target"], None, batch["start"])
        expected = float(crit(traj, batch["truth"]) + crit(graph.traj_map(graph.head.last_raw), batch["truth"]))
    assert total == pytest.approx(expected, rel=1e-5)
    assert float(crit(graph.traj_map(graph.head.last_raw), batch["truth"])) > 0.1 * total  # the raw term is not negligible
