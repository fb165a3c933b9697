"""The in-place basis derivatives and the blocked 1 kHz trajectory derivatives of core/promp
give the values of the previous expressions to the bit (the previous code is written out here
as the reference), for every order, both tasks' configs and phase counts around the block
size (stage 5 evaluates tens of thousands of phases per plan)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.promp import DERIVATIVE_BLOCK, ProMPConfig


def _previous_basis_derivatives(z, config, order):
    """core.promp.basis_derivatives before the in-place rewrite."""
    h = config.width
    d = z[:, None] - config.centres[None, :]
    e = -(d**2) / (2.0 * h)
    b0 = np.exp(e - e.max(axis=1, keepdims=True))
    dh = d / h
    b = [b0, -dh * b0, (dh**2 - 1.0 / h) * b0 if order >= 2 else None,
         (-(dh**3) + 3.0 * d / h**2) * b0 if order >= 3 else None][: order + 1]
    s = [bk.sum(axis=1, keepdims=True) for bk in b]
    psi = [b[0] / s[0]]
    if order >= 1:
        psi.append((b[1] - psi[0] * s[1]) / s[0])
    if order >= 2:
        psi.append((b[2] - 2 * psi[1] * s[1] - psi[0] * s[2]) / s[0])
    if order >= 3:
        psi.append((b[3] - 3 * psi[2] * s[1] - 3 * psi[1] * s[2] - psi[0] * s[3]) / s[0])
    return tuple(psi)


@pytest.mark.parametrize("task", ["rtp", "wpp"])
def test_basis_derivatives_equal_the_previous_expressions(task):
    cfg = ProMPConfig.for_task(task)
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 150, 1333):
        z = np.concatenate([rng.uniform(-0.2, 1.2, n - 1), [1.0]])
        for order in range(4):
            got = promp.basis_derivatives(z, cfg, order)
            want = _previous_basis_derivatives(z, cfg, order)
            assert len(got) == order + 1
            for a, b in zip(got, want):
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("task", ["rtp", "wpp"])
def test_blocked_trajectory_derivatives_equal_one_pass(task):
    cfg = ProMPConfig.for_task(task)
    rng = np.random.default_rng(4)
    w = rng.normal(0.0, 1.0, cfg.n_weights)
    wt = w.reshape(cfg.n_joints, cfg.n_basis).T
    for n in (5, DERIVATIVE_BLOCK - 1, DERIVATIVE_BLOCK, DERIVATIVE_BLOCK + 1, 3 * DERIVATIVE_BLOCK + 17, 20000):
        z = np.sort(rng.uniform(0.0, 1.0, n))  # a time law's phases: sorted, repeats allowed
        z[n // 3: n // 3 + 3] = z[n // 3]
        for order in range(4):
            got = promp.trajectory_derivatives(w, cfg, z, order)
            want = tuple(psi @ wt for psi in _previous_basis_derivatives(z, cfg, order))
            assert len(got) == order + 1
            for a, b in zip(got, want):
                assert a.shape == (n, cfg.n_joints)
                np.testing.assert_array_equal(a, b)


def test_trajectory_derivatives_rejects_a_bad_order():
    cfg = ProMPConfig.for_task("rtp")
    with pytest.raises(ValueError):
        promp.trajectory_derivatives(np.zeros(cfg.n_weights), cfg, np.linspace(0, 1, 3), 4)
