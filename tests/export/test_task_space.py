"""The task-space training loss, its torch forward kinematics, and the start-relative WPP head."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from deepmp_edge.core.promp import ProMPConfig, basis_matrix  # noqa: E402
from deepmp_edge.core.robot import HOME, forward_kinematics  # noqa: E402
from deepmp_edge.export.fk import ContactFK  # noqa: E402
from deepmp_edge.export.losses import TaskSpaceLoss, trajectory_rmse  # noqa: E402
from deepmp_edge.export.models import CNNHead, ZooGraph, Autoencoder, build_head  # noqa: E402
from deepmp_edge.export.losses import promp_map  # noqa: E402


def test_torch_forward_kinematics_matches_the_robot_model():
    q = HOME + np.random.default_rng(3).normal(0.0, 0.6, (40, 7))
    pos, rot = forward_kinematics(q)
    p, z = ContactFK()(torch.tensor(q, dtype=torch.float32))
    np.testing.assert_allclose(p.numpy(), pos, atol=1e-6)
    np.testing.assert_allclose(z.numpy(), rot[:, :, 2], atol=1e-6)


def test_task_loss_ignores_self_motion_that_joint_loss_punishes():
    """Two postures with the finger at the same place: a null-space move of the elbow (found by
    projecting a joint-3 nudge on the Jacobian's null space) costs the joint RMSE its full size but
    the task-space loss only its weak joint term."""
    rng = np.random.default_rng(0)
    q0 = HOME.copy()
    # numerical position Jacobian of the contact point
    eps = 1e-6
    J = np.stack([(forward_kinematics(q0 + eps * e)[0] - forward_kinematics(q0 - eps * e)[0]) / (2 * eps) for e in np.eye(7)], axis=1)
    Jr = np.vstack([J, np.stack([(forward_kinematics(q0 + eps * e)[1][:, 2] - forward_kinematics(q0 - eps * e)[1][:, 2]) / (2 * eps) for e in np.eye(7)], axis=1)])
    null = np.eye(7) - np.linalg.pinv(Jr) @ Jr
    dq = null @ np.eye(7)[2]
    dq *= 0.02 / np.abs(dq).max()
    traj = np.repeat(q0[None, None], 10, axis=1)
    moved = traj + dq
    far = traj + 0.02 * rng.choice([-1.0, 1.0], size=7)  # the same joint size, a real move
    loss = TaskSpaceLoss(10)
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    assert float(trajectory_rmse(t(moved), t(traj))) == pytest.approx(float(trajectory_rmse(t(far), t(traj))), rel=0.8)
    assert float(loss(t(moved), t(traj))) < 0.2 * float(loss(t(far), t(traj)))


def test_start_relative_head_starts_where_the_robot_is_and_exports_the_start_input():
    cfg = ProMPConfig.for_task("wpp")
    n = cfg.n_weights
    head = build_head("cnn_residual", "wpp", n, np.zeros(n), target_dim=9, start_mean=HOME)
    assert isinstance(head, CNNHead) and head.uses_start
    with torch.no_grad():
        head.out.weight.zero_()  # the residual off: the prediction is start + Phi mean = start
    graph = ZooGraph(Autoencoder(), head, promp_map(cfg)).eval()
    assert graph.input_names == ["image", "target", "start"] and graph.output_names[0] == "weights"
    start = torch.tensor(HOME[None] + 0.1, dtype=torch.float32)
    with torch.no_grad():
        w, traj, _ = graph(torch.zeros(1, 3, 256, 256), torch.zeros(1, 9), start)
    np.testing.assert_allclose(traj[0].numpy(), np.repeat(start.numpy(), cfg.n_samples, axis=0), atol=1e-5)
    assert np.allclose(basis_matrix(cfg).sum(axis=1), 1.0)  # why start repeated over the weights is q = start


def test_plain_heads_keep_their_old_state_dict_keys():
    """Checkpoints of heads without the start input load unchanged (no new buffer)."""
    head = build_head("cnn_residual", "wpp", 70, np.zeros(70), target_dim=9)
    assert not head.uses_start and "start_mean" not in head.state_dict()


def test_polar_fourier_encoding_keeps_both_the_offset_and_the_absolute_target():
    """The nipple-polar offset alone loses where the wedge ends (two phantoms, same offset, same
    features); polar+fourier keeps the offset's features and adds the absolute pixel's."""
    from deepmp_edge.core.preprocess import target_tensor

    uv, nip = np.array([[150.0, 110.0], [90.0, 60.0]]), np.array([[120.0, 100.0], [60.0, 50.0]])
    polar, both = target_tensor(uv, "nipple-polar", nip), target_tensor(uv, "polar+fourier", nip)
    np.testing.assert_allclose(polar[0], polar[1], atol=1e-6)
    np.testing.assert_array_equal(both[:, :9], polar)
    np.testing.assert_array_equal(both[:, 9:], target_tensor(uv, "fourier"))
    assert not np.allclose(both[0], both[1])
