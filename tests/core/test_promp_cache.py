"""The ProMP basis caches: same numbers as the direct evaluation, built once, read-only."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp

CFG = promp.ProMPConfig.for_task("wpp")


def test_grid_basis_is_cached_read_only_and_equal_to_the_direct_one():
    for order in range(4):
        a = promp.basis_on_grid(CFG, 150, order)
        assert a is promp.basis_on_grid(CFG, 150, order)  # built once
        assert not a.flags.writeable
        np.testing.assert_array_equal(a, promp.basis(promp.phase(150), CFG, order))
    with pytest.raises(ValueError):
        promp.basis_on_grid(CFG, 150, 4)
    # another config (a hashable value) gets its own entry
    other = CFG.with_(width=0.02)
    assert not np.array_equal(promp.basis_on_grid(other, 150), promp.basis_on_grid(CFG, 150))


def test_derivatives_in_one_pass_equal_each_order():
    z = np.random.default_rng(0).uniform(0, 1, 333)
    w = np.random.default_rng(1).normal(size=CFG.n_weights)
    psis = promp.basis_derivatives(z, CFG, 3)
    outs = promp.trajectory_derivatives(w, CFG, z, 2)
    for order in range(4):
        np.testing.assert_allclose(psis[order], promp.basis(z, CFG, order), rtol=0, atol=1e-12)
    for order in range(3):
        np.testing.assert_allclose(outs[order], promp.weights_to_trajectory(w, CFG, z=z, order=order), atol=1e-9)
    # the cached ridge projector fits what the basis generates
    q = promp.weights_to_trajectory(w, CFG)
    np.testing.assert_allclose(promp.trajectory_to_weights(q, CFG), w, atol=1e-5)
