"""Discrete Dynamic Movement Primitives for 7 joints, as a linear map (numpy only, no I/O).

Each joint follows the transformation system (Ijspeert et al. 2013) on t in [0, 1], tau = 1:

.. math::

    \\dot z = \\alpha_z (\\beta_z (g - y) - z) + f(x), \\qquad \\dot y = z, \\qquad
    \\dot x = -\\alpha_x x, \\qquad
    f(x) = x \\frac{\\sum_i \\psi_i(x) w_i}{\\sum_i \\psi_i(x)}

with :math:`\\psi_i(x) = \\exp(-h_i (x - c_i)^2)`, centres :math:`c_i = \\exp(-\\alpha_x\\, i/(K-1))`.
The forcing term is not scaled by (g - y0): the goal == start degeneracy of the classic form
(a forcing term multiplied by zero, a fit dividing by zero) cannot occur, and the rollout is
exactly linear in (y0, g, w). :func:`rollout_map` returns that map, the exact zero-order-hold
discretisation of the system, so training differentiates through a matrix product and the runtime
rolls out without integrating (Ridge et al. 2020, trajectory-space loss).

Parameter layout of a d-DMP network output, shape (B, 7 + 7 * K): the 7 goals, then the K
forcing weights of joint 1, joint 2, ... (joint-major). The start y0 is the robot's state.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.core.validate import as_array

__all__ = ["DMPConfig", "dmp_basis", "rollout_map", "rollout", "integrate", "fit", "pack", "unpack"]


@dataclass(frozen=True)
class DMPConfig:
    """A discrete DMP for every joint (the reference: alpha_z 25, beta_z 6.25, alpha_x 1, K 25)."""

    n_basis: int = 25
    alpha_z: float = 25.0
    beta_z: float = 6.25
    alpha_x: float = 1.0
    n_samples: int = 150
    substeps: int = 10
    ridge: float = 1e-8
    joint_names: tuple[str, ...] = field(default=JOINT_NAMES)

    def __post_init__(self) -> None:
        if int(self.n_basis) < 2 or int(self.n_samples) < 2 or int(self.substeps) < 1:
            raise ValueError("DMPConfig: n_basis and n_samples must be >= 2, substeps >= 1")
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_params(self) -> int:
        """Goals plus forcing weights: 7 + 7 * K (182 for the reference)."""
        return self.n_joints * (1 + self.n_basis)

    @property
    def centres(self) -> np.ndarray:
        return np.exp(-self.alpha_x * np.linspace(0.0, 1.0, self.n_basis))

    @property
    def widths(self) -> np.ndarray:
        """h_i = K^1.5 / c_i / alpha_x, the usual choice for exponentially spaced centres."""
        return self.n_basis**1.5 / self.centres / self.alpha_x

    def to_dict(self) -> dict:
        d = asdict(self)
        d["joint_names"] = list(self.joint_names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DMPConfig":
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def dmp_basis(x: np.ndarray, config: DMPConfig) -> np.ndarray:
    """Forcing-term features x * psi_i(x) / sum_j psi_j(x), shape (T, K) for x of shape (T,)."""
    x = as_array("x", x, ndim=1)
    e = -config.widths[None, :] * (x[:, None] - config.centres[None, :]) ** 2
    psi = np.exp(e - e.max(axis=1, keepdims=True))
    return x[:, None] * psi / psi.sum(axis=1, keepdims=True)


def _expm2(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix by scaling and squaring of its Taylor series."""
    k = max(0, int(np.ceil(np.log2(max(np.abs(m).sum(), 1e-300)))) + 1)
    a = m / 2**k
    out, term = np.eye(len(m)), np.eye(len(m))
    for i in range(1, 20):
        term = term @ a / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


def rollout_map(config: DMPConfig, n_samples: int | None = None) -> np.ndarray:
    """The linear rollout: y(t_k) = L[k] @ [y0, g, w_1..w_K] for every joint alike.

    Exact for a forcing term held constant over each of ``substeps`` sub-intervals per sample.

    Returns
    -------
    L : array, shape (T, 2 + K); column 0 multiplies y0, column 1 the goal, the rest the weights.
    """
    t_n = config.n_samples if n_samples is None else int(n_samples)
    k = config.n_basis
    steps = (t_n - 1) * config.substeps
    dt = 1.0 / steps
    az, bz = config.alpha_z, config.beta_z
    m = np.array([[0.0, 1.0], [-az * bz, -az]])  # d/dt [y, z]
    ad = _expm2(m * dt)
    bd = np.linalg.solve(m, (ad - np.eye(2)) @ np.array([0.0, 1.0]))  # response to a unit input
    t_mid = (np.arange(steps) + 0.5) * dt
    feats = dmp_basis(np.exp(-config.alpha_x * t_mid), config)  # [steps, K]
    # state columns: sensitivity of [y, z] to each parameter [y0, g, w_1..w_K]
    s = np.zeros((2, 2 + k))
    s[0, 0] = 1.0
    out = np.empty((t_n, 2 + k))
    out[0] = s[0]
    u = np.zeros(2 + k)
    for i in range(steps):
        u[1] = az * bz
        u[2:] = feats[i]
        s = ad @ s + np.outer(bd, u)
        if (i + 1) % config.substeps == 0:
            out[(i + 1) // config.substeps] = s[0]
    return out


def pack(goal: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Network layout from goals (B, 7) and weights (B, 7, K): shape (B, 7 + 7 K)."""
    g = np.atleast_2d(goal)
    w = np.asarray(weights).reshape(len(g), -1)
    return np.concatenate([g, w], axis=1)


def unpack(params: np.ndarray, config: DMPConfig) -> tuple[np.ndarray, np.ndarray]:
    """Split (B, 7 + 7 K) network outputs into goals (B, 7) and weights (B, 7, K)."""
    p = as_array("params", params, shape=(None, config.n_params))
    j = config.n_joints
    return p[:, :j], p[:, j:].reshape(len(p), j, config.n_basis)


def rollout(y0: np.ndarray, goal: np.ndarray, weights: np.ndarray, config: DMPConfig) -> np.ndarray:
    """Roll out DMPs through :func:`rollout_map` (no integration), batched.

    Parameters
    ----------
    y0, goal : array, shape (B, 7) or (7,)
    weights : array, shape (B, 7, K) or (7, K)

    Returns
    -------
    y : array, shape (B, T, 7) or (T, 7)
    """
    single = np.ndim(goal) == 1
    j, k = config.n_joints, config.n_basis
    g = as_array("goal", goal, ndim=(1, 2)).reshape(-1, j)
    y = as_array("y0", y0, ndim=(1, 2)).reshape(-1, j)
    w = as_array("weights", weights, ndim=(2, 3)).reshape(-1, j, k)
    if not (len(g) == len(w) and len(y) in (1, len(g))):
        raise ValueError(f"y0, goal, weights: batch sizes differ ({len(y)}, {len(g)}, {len(w)})")
    y = np.broadcast_to(y, g.shape)
    lmap = rollout_map(config)
    params = np.concatenate([y[:, :, None], g[:, :, None], w], axis=2)  # [B, 7, 2 + K]
    out = np.einsum("tp,bjp->btj", lmap, params)
    return out[0] if single else out


def integrate(y0: np.ndarray, goal: np.ndarray, weights: np.ndarray, config: DMPConfig) -> np.ndarray:
    """Reference rollout by explicit step-by-step integration (RK4 per sub-step), shape (T, 7).

    Independent of :func:`rollout_map`; used to test it.
    """
    y = as_array("y0", y0, shape=(config.n_joints,)).copy()
    g = as_array("goal", goal, shape=(config.n_joints,))
    w = as_array("weights", weights, shape=(config.n_joints, config.n_basis))
    steps = (config.n_samples - 1) * config.substeps
    dt = 1.0 / steps
    z = np.zeros_like(y)
    out = [y.copy()]
    for i in range(steps):
        f = w @ dmp_basis(np.array([np.exp(-config.alpha_x * (i + 0.5) * dt)]), config)[0]

        def deriv(yy: np.ndarray, zz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return zz, config.alpha_z * (config.beta_z * (g - yy) - zz) + f

        k1 = deriv(y, z)
        k2 = deriv(y + 0.5 * dt * k1[0], z + 0.5 * dt * k1[1])
        k3 = deriv(y + 0.5 * dt * k2[0], z + 0.5 * dt * k2[1])
        k4 = deriv(y + dt * k3[0], z + dt * k3[1])
        y = y + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        z = z + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if (i + 1) % config.substeps == 0:
            out.append(y.copy())
    return np.array(out)


def fit(demo: np.ndarray, config: DMPConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit a DMP to one demonstration of any length in trajectory space.

    The demo is mapped to t in [0, 1] by its own length and resampled linearly to T samples;
    y0 and g are its first and last samples; the weights minimise the squared trajectory error
    of the rollout (ridge ``config.ridge``).

    Parameters
    ----------
    demo : array, shape (T_d, 7)

    Returns
    -------
    y0 : array (7,), goal : array (7,), weights : array (7, K)
    """
    d = as_array("demo", demo, shape=(None, config.n_joints))
    if len(d) < 2:
        raise ValueError(f"demo: expected at least 2 samples, got {len(d)}")
    t_src = np.linspace(0.0, 1.0, len(d))
    t_dst = np.linspace(0.0, 1.0, config.n_samples)
    y = np.column_stack([np.interp(t_dst, t_src, d[:, j]) for j in range(config.n_joints)])  # [T, 7]
    y0, g = d[0], d[-1]
    lmap = rollout_map(config)
    resid = y - np.outer(lmap[:, 0], y0) - np.outer(lmap[:, 1], g)  # [T, 7]
    a = lmap[:, 2:]  # [T, K]
    w = np.linalg.solve(a.T @ a + config.ridge * np.eye(config.n_basis), a.T @ resid).T  # [7, K]
    return y0.copy(), g.copy(), w
