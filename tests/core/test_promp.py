"""ProMP core: basis, fit, distribution, conditioning (statistical checks where they apply)."""

import json

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig


def smooth_reach(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A minimum-jerk reach in every joint, shape (len(t), 7)."""
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    q0 = rng.uniform(-1, 1, 7)
    q1 = q0 + rng.uniform(-0.6, 0.6, 7)
    return q0 + s[:, None] * (q1 - q0)


@pytest.mark.parametrize("cfg", [ProMPConfig.for_task("rtp"), ProMPConfig.for_task("wpp"), ProMPConfig.reference("rtp")])
def test_basis_rows_sum_to_one_and_derivatives_match_finite_differences(cfg):
    z = np.linspace(0, 1, 101)
    psi = promp.basis(z, cfg)
    np.testing.assert_allclose(psi.sum(axis=1), 1.0, atol=1e-12)
    assert psi.min() >= 0
    eps = 1e-5
    for order in (1, 2, 3):
        fd = (promp.basis(z + eps, cfg, order - 1) - promp.basis(z - eps, cfg, order - 1)) / (2 * eps)
        scale = np.abs(promp.basis(z, cfg, order)).max()
        np.testing.assert_allclose(promp.basis(z, cfg, order), fd, atol=1e-6 * scale)
        # derivatives of a partition of unity sum to zero
        np.testing.assert_allclose(promp.basis(z, cfg, order).sum(axis=1), 0.0, atol=1e-8 * scale)


def test_centres_and_shape_follow_the_reference_convention():
    cfg = ProMPConfig(n_basis=8, width=0.07)
    np.testing.assert_allclose(cfg.centres, np.arange(8) / 7)
    assert promp.basis_matrix(cfg).shape == (150, 8)
    assert cfg.n_weights == 56 and ProMPConfig.for_task("wpp").n_weights == 70


def test_fit_reconstructs_smooth_trajectories_of_any_length():
    rng = np.random.default_rng(0)
    cfg = ProMPConfig.for_task("rtp")
    demos = [smooth_reach(np.linspace(0, 1, n), rng) for n in (97, 150, 233, 150)]
    w = promp.fit_weights(demos, cfg)
    assert w.shape == (4, 56)
    for d, wi in zip(demos, w):
        rec = promp.weights_to_trajectory(wi, cfg, z=np.linspace(0, 1, len(d)))
        rmse = np.sqrt(np.mean((rec - d) ** 2))
        assert rmse < 2e-3, rmse  # stated tolerance: 2 mrad RMSE on a minimum-jerk reach


def test_default_weights_stay_on_the_trajectory_scale_and_reference_width_blows_up():
    rng = np.random.default_rng(1)
    d = smooth_reach(np.linspace(0, 1, 150), rng)
    w = promp.fit_weights([d], ProMPConfig.for_task("rtp")).reshape(7, 8)
    span = d.max(0) - d.min(0)
    assert np.all(w.max(1) <= d.max(0) + 0.25 * span + 1e-3)
    assert np.all(w.min(1) >= d.min(0) - 0.25 * span - 1e-3)
    # the paper's wide basis with lambda = 0 produces weights far outside the joint range
    w_ref = promp.fit_weights([d], ProMPConfig.reference("rtp").with_(ridge=0.0))
    w_reg = promp.fit_weights([d], ProMPConfig.reference("rtp"))
    assert np.abs(w_ref).max() > np.abs(w_reg).max()
    assert np.abs(w_reg).max() < 50


def test_batched_weights_trajectory_round_trip_without_loop():
    rng = np.random.default_rng(2)
    cfg = ProMPConfig.for_task("wpp")
    w = rng.normal(size=(32, cfg.n_weights))
    q = promp.weights_to_trajectory(w, cfg)
    assert q.shape == (32, 150, 7)
    np.testing.assert_allclose(promp.trajectory_to_weights(q, cfg), w, atol=1e-4)
    # joint-major: weight block j drives joint j only
    w1 = np.zeros(cfg.n_weights)
    w1[3 * cfg.n_basis : 4 * cfg.n_basis] = 1.0
    q1 = promp.weights_to_trajectory(w1, cfg)
    np.testing.assert_allclose(q1[:, 3], 1.0)
    np.testing.assert_allclose(np.delete(q1, 3, axis=1), 0.0)


def test_observation_matrix_matches_weights_to_trajectory():
    rng = np.random.default_rng(3)
    cfg = ProMPConfig.for_task("rtp")
    w = rng.normal(size=cfg.n_weights)
    z = rng.uniform(0, 1, 13)
    h = promp.observation_matrix(z, cfg, order=1)
    np.testing.assert_allclose(h @ w, promp.weights_to_trajectory(w, cfg, z=z, order=1).ravel())


def test_marginal_variance_matches_monte_carlo():
    rng = np.random.default_rng(4)
    cfg = ProMPConfig.for_task("rtp")
    demos = [smooth_reach(np.linspace(0, 1, 150), rng) for _ in range(40)]
    dist = promp.fit_distribution(promp.fit_weights(demos, cfg), cfg, noise=1e-4)
    mean, cov = promp.marginal(dist)
    samples = promp.sample(dist, 20000, rng)
    q = promp.weights_to_trajectory(samples, cfg) + rng.normal(scale=1e-2, size=(20000, 150, 7))
    np.testing.assert_allclose(q.mean(0), mean, atol=4 * np.sqrt(cov.diagonal(0, 1, 2).max() / 20000) + 1e-3)
    mc_var = q.var(0)
    an_var = np.diagonal(cov, axis1=1, axis2=2)
    # relative error of a variance estimate from n samples ~ sqrt(2/n) = 1%; allow 5 sigma
    np.testing.assert_allclose(mc_var, an_var, rtol=0.05)


def test_conditioning_passes_through_via_points_and_shrinks_variance():
    rng = np.random.default_rng(5)
    cfg = ProMPConfig.for_task("rtp")
    demos = [smooth_reach(np.linspace(0, 1, 150), rng) for _ in range(30)]
    dist = promp.fit_distribution(promp.fit_weights(demos, cfg), cfg)
    q_start, q_mid = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    cond = promp.condition(dist, [0.0, 0.4], np.stack([q_start, q_mid]))
    mean, cov = promp.marginal(cond, np.array([0.0, 0.4]))
    np.testing.assert_allclose(mean, np.stack([q_start, q_mid]), atol=1e-4)
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) < 1e-6)
    # every sample of the conditioned ProMP passes through the via-point too
    s = promp.weights_to_trajectory(promp.sample(cond, 50, rng), cfg, z=np.array([0.0]))
    np.testing.assert_allclose(s[:, 0], np.broadcast_to(q_start, (50, 7)), atol=1e-3)
    _, prior_cov = promp.marginal(dist, np.array([0.4]))
    assert np.trace(cov[1]) < np.trace(prior_cov[0])


def test_config_round_trips_through_json():
    cfg = ProMPConfig(n_basis=10, width=0.02, n_samples=120, ridge=1e-5)
    text = cfg.to_json()
    assert json.loads(text)["joint_names"][0] == "panda_joint1"
    assert ProMPConfig.from_json(text) == cfg
    with pytest.raises(ValueError, match="unknown"):
        ProMPConfig.from_dict({**cfg.to_dict(), "colour": 1})


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda c: promp.weights_to_trajectory(np.zeros(55), c), "weights"),
        (lambda c: promp.weights_to_trajectory(np.full(56, np.nan), c), "weights.*NaN"),
        (lambda c: promp.trajectory_to_weights(np.zeros((150, 6)), c), "trajectory"),
        (lambda c: promp.fit_weights([np.zeros((10, 7)), np.zeros((10, 3))], c), r"demos\[1\]"),
        (lambda c: promp.fit_weights([np.array([["a"] * 7] * 3)], c), r"demos\[0\].*dtype"),
        (lambda c: promp.condition(promp.fit_distribution(np.eye(56)[:3], c), 0.0, np.zeros(6)), "q"),
        (lambda c: promp.basis(np.zeros((3, 3)), c), "z"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call(ProMPConfig.for_task("rtp"))


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="width"):
        ProMPConfig(width=-1.0)
    with pytest.raises(ValueError, match="task"):
        ProMPConfig.for_task("spiral")
