"""Training losses: the paper's trajectory RMSE, through the one basis matrix of deepmp_edge.core.promp.

.. math::

    L = \\sqrt{\\frac{1}{B T 7} \\sum_{b,t,j} (\\hat q_{btj} - q_{btj})^2}, \\qquad
    \\hat q_b = \\Phi \\hat\\theta_b

The basis matrix (ProMP models) and the rollout map (d-DMP) are built by
:func:`deepmp_edge.core.promp.basis_matrix` and :func:`deepmp_edge.core.dmp.rollout_map` and wrapped in
:class:`deepmp_edge.export.models.ProMPMap` / :class:`deepmp_edge.export.models.DMPMap`; nothing here re-implements them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from deepmp_edge.core.dmp import DMPConfig, rollout_map
from deepmp_edge.core.promp import ProMPConfig, basis_matrix

from deepmp_edge.export.fk import ContactFK
from deepmp_edge.export.models import DMPMap, ProMPMap

__all__ = ["trajectory_rmse", "promp_map", "dmp_map", "mse", "LOSSES", "TaskSpaceLoss"]

#: Head losses by name (recorded in the card): ``joint`` the paper's trajectory RMSE in joint
#: space, ``task`` :class:`TaskSpaceLoss`.
LOSSES = ("joint", "task")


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


@dataclass(frozen=True)
class TaskSpaceScales:
    """Scales that make the terms of :class:`TaskSpaceLoss` dimensionless (one unit each)."""

    position_m: float = 0.01  # 1 cm of contact position
    axis: float = 0.1  # 0.1 of the finger axis' unit vector (about 6 deg)
    joint_rad: float = 0.1  # 0.1 rad of joint error (a regulariser of the posture the planner seeds IK with)
    steps: int = 16  # time samples of the path terms (the last sample is always one)
    end_weight: float = 1.0  # weight of the final contact-position term (the paper's AveED) against the path's

    def to_dict(self) -> dict:
        return asdict(self)


class TaskSpaceLoss(nn.Module):
    """Trajectory loss in the space the task is judged in: where the finger is and points.

    .. math::

        L = \\frac{e_p + w_T e_p(T)}{s_p} + \\frac{e_z}{s_z} + \\frac{e_q}{s_q}

    with :math:`e_p` the RMS contact-position error over ``steps`` evenly spaced samples,
    :math:`e_p(T)` the RMS final contact-position error (the paper's AveED; weight :math:`w_T`,
    ``scales.end_weight``, 1 unless a card says otherwise), :math:`e_z` the RMS
    error of the finger axis (the contact frame's z column) and :math:`e_q` the joint RMSE.
    Joint space alone is the wrong space for a redundant arm: demonstrations of the same wedge
    differ by up to 0.27 rad on joint 5 (elbow and wrist drift) that moves the finger little, so
    a joint-space fit averages postures whose forward kinematics lands tens of mm off.

    Parameters
    ----------
    n_samples : int
        T of the trajectories the loss receives (B, T, 7).
    """

    def __init__(self, n_samples: int, scales: TaskSpaceScales = TaskSpaceScales()) -> None:
        super().__init__()
        self.fk = ContactFK()
        self.scales = scales
        idx = np.unique(np.round(np.linspace(0, n_samples - 1, scales.steps)).astype(int))
        self.register_buffer("idx", torch.as_tensor(idx, dtype=torch.long))

    def forward(self, pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        s = self.scales
        p_hat, z_hat = self.fk(pred[:, self.idx])
        p, z = self.fk(truth[:, self.idx])
        e_path = torch.sqrt(torch.mean(((p_hat - p) ** 2).sum(-1)) + 1e-12)
        e_end = torch.sqrt(torch.mean(((p_hat[:, -1] - p[:, -1]) ** 2).sum(-1)) + 1e-12)
        e_axis = torch.sqrt(torch.mean(((z_hat - z) ** 2).sum(-1)) + 1e-12)
        return (e_path + s.end_weight * e_end) / s.position_m + e_axis / s.axis + trajectory_rmse(pred, truth) / s.joint_rad
