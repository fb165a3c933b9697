"""core/promp.condition_mean: condition()'s mean to the bit, without the covariance update."""

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig


@pytest.mark.parametrize("n_basis, n_via", [(8, 1), (20, 1), (20, 24), (25, 3)])
def test_condition_mean_is_conditions_mean_bit_for_bit(n_basis, n_via):
    cfg = ProMPConfig(n_basis=n_basis)
    rng = np.random.default_rng(n_basis * 100 + n_via)
    a = rng.normal(size=(cfg.n_weights, cfg.n_weights))
    dist = promp.ProMPDistribution(mean=rng.normal(size=cfg.n_weights), cov=a @ a.T / cfg.n_weights, config=cfg)
    z = 0.0 if n_via == 1 else np.sort(rng.uniform(0, 1, n_via))
    q = rng.normal(size=7) if n_via == 1 else rng.normal(size=(n_via, 7))
    for var in (1e-10, rng.uniform(1e-8, 1e-4, 7 * n_via)):
        full = promp.condition(dist, z, q, obs_var=var)
        assert promp.condition_mean(dist, z, q, obs_var=var).tobytes() == full.mean.tobytes()


def test_condition_still_matches_the_textbook_formula():
    cfg = ProMPConfig(n_basis=8)
    rng = np.random.default_rng(5)
    a = rng.normal(size=(cfg.n_weights, cfg.n_weights))
    cov = a @ a.T / cfg.n_weights + 1e-3 * np.eye(cfg.n_weights)
    dist = promp.ProMPDistribution(mean=rng.normal(size=cfg.n_weights), cov=cov, config=cfg)
    q = rng.normal(size=(2, 7))
    h = promp.observation_matrix(np.array([0.0, 1.0]), cfg)
    k = cov @ h.T @ np.linalg.inv(h @ cov @ h.T + 1e-6 * np.eye(14))
    got = promp.condition(dist, [0.0, 1.0], q, obs_var=1e-6)
    np.testing.assert_allclose(got.mean, dist.mean + k @ (q.ravel() - h @ dist.mean), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(got.cov, cov - k @ h @ cov, rtol=1e-7, atol=1e-10)
