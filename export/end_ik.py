"""The end-point architecture's IK layer (issue 11): predict where the wedge ends, then reach it.

A WPP CNN head maps its features to 7 N ProMP weights; where the finger ends is the Panda's
forward kinematics of the last posture, a function the small dense head fits poorly (the plain
CNN's end error is ~6 mm RMS in each of along, across and height, while a cubic least-squares fit
of the end *point* on the same inputs reaches 3.4 mm: benchmarks/results/wpp-headroom.md). The
end-point architecture lets the network say the end point, a 3-vector, and moves the predicted
weights there inside the graph:

.. math::

    q_T = \\Phi_T W, \\quad e = \\hat p - \\mathrm{FK}(q_T), \\quad
    \\Delta q = J^\\top (J J^\\top + \\lambda I)^{-1} e, \\quad W \\leftarrow W + \\Delta q\\, c^\\top

(``steps`` damped Gauss-Newton steps; :math:`J` the contact position's Jacobian at :math:`q_T`
by central differences, treated as a constant for the gradient; :math:`c` the basis weights of a
smoothstep ramp 0 -> 1 over the motion, exactly 0 at the start and 1 at the end, so the start
posture stays as predicted). Only standard ONNX operators: the 3x3 solve is the adjugate.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from deepmp_edge.export.fk import ContactFK

__all__ = ["EndIK", "ramp_weights", "solve3"]


def ramp_weights(phi: np.ndarray) -> np.ndarray:
    """Basis weights c (N,) of the smoothstep ramp 3 s^2 - 2 s^3 over the basis matrix's rows
    ``phi`` (T, N): least squares subject to exactly 0 at the first row and 1 at the last
    (the KKT system of the equality-constrained fit)."""
    phi = np.asarray(phi, dtype=np.float64)
    s = np.linspace(0.0, 1.0, len(phi))
    n = phi.shape[1]
    cons = phi[[0, -1]]  # [2, N]
    kkt = np.block([[phi.T @ phi, cons.T], [cons, np.zeros((2, 2))]])
    rhs = np.concatenate([phi.T @ (3 * s**2 - 2 * s**3), [0.0, 1.0]])
    return np.linalg.lstsq(kkt, rhs, rcond=None)[0][:n]


def solve3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x with a x = b for a batch of 3x3 systems, a (B, 3, 3), b (B, 3) (Cramer / adjugate)."""
    c0, c1, c2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]  # columns, [B, 3]
    x12 = torch.cross(c1, c2, dim=1)
    det = (c0 * x12).sum(1, keepdim=True)  # [B, 1]
    x0 = (b * x12).sum(1)
    x1 = (c0 * torch.cross(b, c2, dim=1)).sum(1)
    x2 = (c0 * torch.cross(c1, b, dim=1)).sum(1)
    return torch.stack([x0, x1, x2], dim=1) / det


class EndIK(nn.Module):
    """(weights (B, 7 N), end point (B, 3)) -> weights whose last posture's contact is at the point.

    Parameters
    ----------
    phi : array, shape (T, N)
        The ProMP basis matrix of the graph's trajectory map.
    steps : int
        Damped Gauss-Newton steps (2 take a 10 mm miss to well under 0.1 mm).
    damping : float
        lambda, m^2 (keeps the step finite near a singular posture).
    eps : float
        Central-difference step of the Jacobian, rad (large enough that float32 rounding in the
        FK, which differs between torch and onnxruntime, stays far below the parity tolerance;
        the truncation error is O(eps^2), about 2e-5 relative).
    """

    def __init__(self, phi: np.ndarray, steps: int = 2, damping: float = 1e-4, eps: float = 1e-2) -> None:
        super().__init__()
        phi = np.asarray(phi, dtype=np.float64)
        self.register_buffer("phi_end", torch.as_tensor(phi[-1].copy(), dtype=torch.float32))
        self.register_buffer("ramp", torch.as_tensor(ramp_weights(phi), dtype=torch.float32))
        self.register_buffer("probe", torch.eye(7, dtype=torch.float32) * eps)
        # the step count and damping travel in the state dict, so a checkpoint rebuilds the same layer
        self.register_buffer("settings", torch.tensor([float(steps), float(damping), float(eps)], dtype=torch.float64))
        self.fk = ContactFK()
        self.steps, self.damping, self.eps = int(steps), float(damping), float(eps)

    @classmethod
    def from_state(cls, phi: np.ndarray, state: dict, prefix: str = "head.end_ik.") -> "EndIK":
        """The layer a state dict was saved from (its ``settings`` buffer: steps, damping, eps)."""
        steps, damping, eps = (float(x) for x in state[prefix + "settings"])
        return cls(phi, steps=int(steps), damping=damping, eps=eps)

    def end_posture(self, w: torch.Tensor) -> torch.Tensor:
        """(B, 7 N) joint-major weights -> the last posture (B, 7)."""
        return torch.matmul(w.reshape(w.shape[0], 7, -1), self.phi_end)

    def forward(self, w: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        b = w.shape[0]
        wm = w.reshape(b, 7, -1)  # [B, 7, N]
        eye = torch.eye(3, dtype=w.dtype, device=w.device)[None] * self.damping
        for _ in range(self.steps):
            q = torch.matmul(wm, self.phi_end)  # [B, 7]
            # one FK pass over the posture and its 14 probes q +- eps e_j: [B, 15, 7] -> [B, 15, 3]
            qd = q.detach()[:, None, :]
            pts, _ = self.fk(torch.cat([q[:, None, :], qd + self.probe[None], qd - self.probe[None]], dim=1))
            p = pts[:, 0]  # [B, 3]
            with torch.no_grad():
                jac = ((pts[:, 1:8] - pts[:, 8:]) / (2 * self.eps)).transpose(1, 2)  # [B, 3, 7], central differences
                a = torch.matmul(jac, jac.transpose(1, 2)) + eye  # [B, 3, 3]
            x = solve3(a, goal - p)  # [B, 3]
            dq = torch.matmul(jac.transpose(1, 2), x[:, :, None])[:, :, 0]  # [B, 7]
            wm = wm + dq[:, :, None] * self.ramp[None, None, :]
        return wm.reshape(b, -1)
