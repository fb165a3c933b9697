"""DMP core: the linear rollout map equals integration; fits reproduce demonstrations."""

import numpy as np
import pytest

from deepmp_edge.core import dmp
from deepmp_edge.core.dmp import DMPConfig


def test_rollout_map_equals_step_by_step_integration():
    cfg = DMPConfig()
    rng = np.random.default_rng(0)
    y0, g, w = rng.normal(size=7), rng.normal(size=7), 30 * rng.normal(size=(7, 25))
    np.testing.assert_allclose(dmp.rollout(y0, g, w, cfg), dmp.integrate(y0, g, w, cfg), atol=1e-8)


def test_rollout_is_linear_and_batched():
    cfg = DMPConfig()
    rng = np.random.default_rng(1)
    y0, g, w = rng.normal(size=(5, 7)), rng.normal(size=(5, 7)), rng.normal(size=(5, 7, 25))
    out = dmp.rollout(y0, g, w, cfg)
    assert out.shape == (5, cfg.n_samples, 7)
    np.testing.assert_allclose(out[2], dmp.rollout(y0[2], g[2], w[2], cfg))
    both = dmp.rollout(y0[0] + y0[1], g[0] + g[1], w[0] + w[1], cfg)
    np.testing.assert_allclose(both, out[0] + out[1], atol=1e-12)


def test_unforced_dmp_starts_at_y0_and_converges_to_goal():
    cfg = DMPConfig(n_samples=200)
    y = dmp.rollout(np.zeros(7), np.ones(7), np.zeros((7, 25)), cfg)
    np.testing.assert_allclose(y[0], 0.0)
    assert np.all(np.abs(y[-1] - 1.0) < 0.01)  # critically damped, alpha_z = 4 beta_z
    assert np.all(np.diff(y, axis=0) >= -1e-12)  # no overshoot


def minimum_jerk(t):
    return 10 * t**3 - 15 * t**4 + 6 * t**5


def test_fit_reproduces_a_demonstration_of_any_length():
    cfg = DMPConfig()
    t = np.linspace(0, 1, 211)
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    demo = a + minimum_jerk(t)[:, None] * (b - a) + 0.1 * np.sin(np.pi * t)[:, None] ** 2
    y0, g, w = dmp.fit(demo, cfg)
    rec = dmp.rollout(y0, g, w, cfg)
    ref = np.column_stack([np.interp(np.linspace(0, 1, cfg.n_samples), t, demo[:, j]) for j in range(7)])
    assert np.sqrt(np.mean((rec - ref) ** 2)) < 5e-3
    np.testing.assert_allclose(rec[0], demo[0])


def test_goal_equal_to_start_is_not_degenerate():
    """An out-and-back motion (g == y0) is fitted and reproduced; a scaled forcing term could not."""
    cfg = DMPConfig()
    t = np.linspace(0, 1, 150)
    demo = 0.3 + 0.4 * np.sin(np.pi * minimum_jerk(t))[:, None] ** 2 * np.arange(1, 8) / 7
    y0, g, w = dmp.fit(demo, cfg)
    np.testing.assert_allclose(g, y0)
    assert np.all(np.isfinite(w))
    rec = dmp.rollout(y0, g, w, cfg)
    assert np.sqrt(np.mean((rec - demo) ** 2)) < 5e-3
    assert np.abs(rec - demo).max() > 0 and np.abs(rec).max() > 0.5  # the motion is really there


def test_pack_unpack_round_trip_uses_the_reference_layout():
    cfg = DMPConfig()
    assert cfg.n_params == 182
    rng = np.random.default_rng(3)
    g, w = rng.normal(size=(4, 7)), rng.normal(size=(4, 7, 25))
    p = dmp.pack(g, w)
    assert p.shape == (4, 182)
    g2, w2 = dmp.unpack(p, cfg)
    np.testing.assert_array_equal(g2, g)
    np.testing.assert_array_equal(w2, w)


def test_bad_inputs_name_the_argument():
    cfg = DMPConfig()
    with pytest.raises(ValueError, match="demo"):
        dmp.fit(np.zeros((10, 6)), cfg)
    with pytest.raises(ValueError, match="goal.*NaN"):
        dmp.rollout(np.zeros(7), np.full(7, np.nan), np.zeros((7, 25)), cfg)
    with pytest.raises(ValueError, match="params"):
        dmp.unpack(np.zeros((2, 181)), cfg)
