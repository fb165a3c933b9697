"""Training losses: the paper's trajectory RMSE, through the one basis matrix of deepmp_edge.core.promp.

.. math::

    L = \\sqrt{\\frac{1}{B T 7} \\sum_{b,t,j} (\\hat q_{btj} - q_{btj})^2}, \\qquad
    \\hat q_b = \\Phi \\hat\\theta_b

The basis matrix (ProMP models) and the rollout map (d-DMP) are built by
:func:`deepmp_edge.core.promp.basis_matrix` and :func:`deepmp_edge.core.dmp.rollout_map` and wrapped in
:class:`deepmp_edge.export.models.ProMPMap` / :class:`deepmp_edge.export.models.DMPMap`; nothing here re-implements them.
"""

from __future__ import annotations

import torch

from deepmp_edge.core.dmp import DMPConfig, rollout_map
from deepmp_edge.core.promp import ProMPConfig, basis_matrix

from deepmp_edge.export.models import DMPMap, ProMPMap

__all__ = ["trajectory_rmse", "promp_map", "dmp_map", "mse"]


def promp_map(config: ProMPConfig) -> ProMPMap:
    """Weights (B, 7 N) -> trajectory (B, T, 7) with Phi = basis_matrix(config) as a constant."""
    return ProMPMap(basis_matrix(config), config.n_joints)


def dmp_map(config: DMPConfig) -> DMPMap:
    """(start, params) -> trajectory (B, T, 7) with L = rollout_map(config) as a constant."""
    return DMPMap(rollout_map(config), config.n_joints)


def trajectory_rmse(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Root mean squared joint error over batch, time and joints (a scalar, rad).

    Parameters
    ----------
    pred, truth : tensor, shape (B, T, 7)
    """
    return torch.sqrt(torch.mean((pred - truth) ** 2) + 1e-12)


def mse(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every element (the autoencoder's loss)."""
    return torch.mean((pred - truth) ** 2)
