"""Differentiable Panda forward kinematics in torch, for task-space training losses.

The chain's constants (each joint's placement in its parent, the contact frame's placement in
joint 7) are read once from the one robot model of :func:`deepmp_edge.core.robot.load_panda`, so
this reproduces :func:`deepmp_edge.core.robot.forward_kinematics` (a test checks it to 1e-6 m)
without re-typing any kinematic parameter. Every Panda joint is a revolute joint about its local
z axis (checked when the chain is read).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from torch import nn

from deepmp_edge.core.robot import CONTACT_FRAME, N_JOINTS, load_panda

__all__ = ["chain_constants", "ContactFK"]


@lru_cache(maxsize=4)
def chain_constants(frame: str = CONTACT_FRAME) -> tuple[np.ndarray, np.ndarray]:
    """Placements of the 7 joints in their parents and of ``frame`` in joint 7.

    Returns
    -------
    joints : array, shape (7, 4, 4), homogeneous parent <- joint transforms at q = 0
    tip : array, shape (4, 4), joint 7 <- ``frame``
    """
    panda = load_panda()
    model = panda.model
    mats = []
    for j in range(1, N_JOINTS + 1):
        if model.joints[j].shortname() != "JointModelRZ" or model.parents[j] != j - 1:
            raise RuntimeError(f"joint {j}: expected a serial chain of z-revolute joints, got {model.joints[j].shortname()}")
        mats.append(np.asarray(model.jointPlacements[j].homogeneous, dtype=float))
    fid = model.getFrameId(frame)
    f = model.frames[fid]
    if f.parentJoint != N_JOINTS:
        raise RuntimeError(f"{frame}: expected a frame on joint {N_JOINTS}, got joint {f.parentJoint}")
    return np.stack(mats), np.asarray(f.placement.homogeneous, dtype=float)


class ContactFK(nn.Module):
    """q (..., 7) -> contact-frame position (..., 3) in metres and z axis (..., 3), float32."""

    def __init__(self, frame: str = CONTACT_FRAME) -> None:
        super().__init__()
        joints, tip = chain_constants(frame)
        self.register_buffer("joints", torch.as_tensor(joints, dtype=torch.float32))
        self.register_buffer("tip", torch.as_tensor(tip, dtype=torch.float32))

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = q.shape[:-1]
        qf = q.reshape(-1, q.shape[-1])
        c, s = torch.cos(qf), torch.sin(qf)  # [M, 7]
        t = self.joints[0][None]  # [1, 4, 4]: broadcast to [M, 4, 4] by the first joint (no batch-sized expand, so
        # torch.export keeps the batch axis symbolic)
        for j in range(qf.shape[1]):
            tj = t @ self.joints[j] if j else t
            # right-multiply by Rz(q_j): columns x, y of the rotation mix, z and translation stay
            x, y = tj[:, :, 0], tj[:, :, 1]
            cj, sj = c[:, j : j + 1], s[:, j : j + 1]
            cx = cj * x + sj * y  # [M, 4]
            t = torch.stack([cx, -sj * x + cj * y, tj[:, :, 2].expand_as(cx), tj[:, :, 3].expand_as(cx)], dim=2)
        t = t @ self.tip
        return t[:, :3, 3].reshape(*shape, 3), t[:, :3, 2].reshape(*shape, 3)
