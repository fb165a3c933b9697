"""Conditioning the predicted ProMP on what the robot and the camera measure (numpy only).

The network predicts the motion: a weight vector, read as the mean of a Gaussian whose
covariance is the model card's test-residual covariance (how wrong the model has been). The
robot's state and the camera give via-points the model can only guess: q(0), the goal contact
q(T), and for a wedge path the contact along the skin. Gaussian conditioning (Paraschos et al.
2013) bends the prediction through them with the least change the covariance allows
(:func:`deepmp_edge.core.promp.condition`).

The card's covariance comes from a few dozen test residuals, so it is rank deficient in places
(the RTP start is always HOME: near-zero variance there) and noisy. :func:`prior_covariance`
regularises it with a smooth per-joint kernel over the basis centres, so that every joint can
move everywhere and a correction spreads smoothly along the phase instead of as a kink.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig, ProMPDistribution
from deepmp_edge.core.validate import as_array

__all__ = ["ConditioningStep", "prior_covariance", "condition_on_via_points", "refine"]


@dataclass(frozen=True)
class ConditioningStep:
    """What one conditioning step moved (recorded in the plan).

    Attributes
    ----------
    name : str
        'start', 'goal' or 'surface'.
    joint_change : float
        Largest joint change of the trajectory it caused, rad.
    contact_change : float
        Largest move of the contact point it caused, metres (NaN if not measured).
    detail : str
    """

    name: str
    joint_change: float
    contact_change: float
    detail: str = ""

    def to_dict(self) -> dict:
        c = self.contact_change
        return {"name": self.name, "joint_change_rad": float(self.joint_change),
                "contact_change_m": None if not np.isfinite(c) else float(c), "detail": self.detail}


def prior_covariance(card_cov: np.ndarray | None, config: ProMPConfig, floor_std: float,
                     length: float, nugget: float = 0.1) -> np.ndarray:
    """Regularised weight covariance: the card's plus a smooth per-joint kernel.

    ``Sigma = Sigma_card + floor_std^2 * blockdiag_j(K + nugget I)`` with
    ``K_ik = exp(-(c_i - c_k)^2 / (2 l^2))`` over the basis centres ``c`` (phase units): the
    kernel correlates neighbouring weights (a correction spreads smoothly), the nugget keeps it
    well conditioned (a Gaussian kernel alone is numerically singular) and leaves every weight
    some freedom of its own.

    Parameters
    ----------
    card_cov : array, shape (7 N, 7 N), or None
    config : ProMPConfig
    floor_std : float, rad
    length : float, kernel length in phase units

    Returns
    -------
    cov : array, shape (7 N, 7 N)
    """
    n, j = config.n_basis, config.n_joints
    c = np.linspace(0.0, 1.0, n)
    k = np.exp(-((c[:, None] - c[None, :]) ** 2) / (2.0 * length**2)) + nugget * np.eye(n)  # [N, N]
    smooth = np.kron(np.eye(j), k) * floor_std**2  # joint-major blocks [7N, 7N]
    if card_cov is None:
        return smooth
    card = as_array("card_cov", card_cov, shape=(config.n_weights, config.n_weights))
    return 0.5 * (card + card.T) + smooth


def condition_on_via_points(mean: np.ndarray, cov: np.ndarray, z: np.ndarray, q: np.ndarray,
                            std: float | np.ndarray, config: ProMPConfig) -> np.ndarray:
    """Posterior mean weights given joint via-points ``q(z_v) = q_v`` (each with std ``std``).

    Parameters
    ----------
    mean : array, shape (7 N,)
    cov : array, shape (7 N, 7 N)
    z : array, shape (V,), phases in [0, 1]
    q : array, shape (V, 7)
    std : float or array (V,), rad: how tightly each via-point holds (1e-5 = exactly)

    Returns
    -------
    weights : array, shape (7 N,)
    """
    z = np.atleast_1d(as_array("z", z, ndim=(0, 1)))
    q = as_array("q", q, shape=(len(z), config.n_joints))
    var = np.repeat(np.broadcast_to(np.asarray(std, dtype=float) ** 2, (len(z),)), config.n_joints)
    dist = ProMPDistribution(mean=as_array("mean", mean, shape=(config.n_weights,)), cov=cov, config=config)
    return promp.condition_mean(dist, z, q, obs_var=var)


def refine(mean: np.ndarray, cov: np.ndarray, config: ProMPConfig, n_basis: int) -> tuple[np.ndarray, np.ndarray, ProMPConfig]:
    """The same Gaussian over trajectories in a ProMP with ``n_basis`` basis functions.

    A wedge on the measured skin turns the wrist faster than 10 basis functions can follow
    (the finger's edge then digs in between via-points); the finer basis keeps the model's mean
    and covariance (mapped by the least-squares map ``A = pinv(Phi_fine) Phi`` on the phase grid,
    per joint) and lets the via-points hold. Width scales with the centre spacing as the zoo's.

    Returns
    -------
    mean (7 M,), cov (7 M, 7 M), config (M basis functions)
    """
    width = config.width * ((config.n_basis - 1) / (n_basis - 1)) ** 2
    fine = config.with_(n_basis=n_basis, width=width)
    phi = promp.basis_matrix(config)  # [T, N]
    phi_f = promp.basis_matrix(fine)  # [T, M]
    a = np.linalg.lstsq(phi_f.T @ phi_f + fine.ridge * np.eye(n_basis), phi_f.T @ phi, rcond=None)[0]  # [M, N]
    big = np.kron(np.eye(config.n_joints), a)  # joint-major [7M, 7N]
    return big @ mean, big @ cov @ big.T, fine
