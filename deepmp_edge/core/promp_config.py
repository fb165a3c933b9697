"""The ProMP weight space: :class:`ProMPConfig` (basis count and width, samples, ridge, joints).

Frozen and serialised into every zoo card; the maths on it is :mod:`deepmp_edge.core.promp`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from deepmp_edge.core.joints import JOINT_NAMES

__all__ = ["ProMPConfig"]


@dataclass(frozen=True)
class ProMPConfig:
    """Everything that defines a ProMP weight space; serialised into every zoo card.

    Attributes
    ----------
    n_basis : int
        N, basis functions per joint (the reference: 8 for RTP, 10 for WPP).
    width : float
        h, the variance of each Gaussian in phase units (the reference: 0.07).
    n_samples : int
        T, samples of a trajectory after fitting (the reference: 150).
    ridge : float
        lambda of the ridge fit (lambda I + Phi^T Phi)^-1 Phi^T q.
    joint_names : tuple of str
        Joint order of the weight blocks and trajectory columns.
    """

    n_basis: int = 8
    width: float = 0.01
    n_samples: int = 150
    ridge: float = 1e-6
    joint_names: tuple[str, ...] = field(default=JOINT_NAMES)

    def __post_init__(self) -> None:
        if int(self.n_basis) < 2:
            raise ValueError(f"n_basis: expected >= 2, got {self.n_basis}")
        if not (np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"width: expected a positive variance, got {self.width}")
        if int(self.n_samples) < 2:
            raise ValueError(f"n_samples: expected >= 2, got {self.n_samples}")
        if not (np.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge: expected >= 0, got {self.ridge}")
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_weights(self) -> int:
        return self.n_joints * self.n_basis

    @property
    def centres(self) -> np.ndarray:
        """Basis centres, shape (N,), from 0 to 1 inclusive."""
        return np.linspace(0.0, 1.0, self.n_basis)

    @classmethod
    def for_task(cls, task: str) -> "ProMPConfig":
        """The zoo's default for ``task`` ('rtp' or 'wpp'): the paper's N, a well-conditioned width.

        The width is half the squared centre spacing (h = 0.5 / (N - 1)^2), which keeps the fit
        well conditioned and the weights on the trajectory's own scale (docs/facts.md section 1).
        """
        n = _task_basis(task)
        return cls(n_basis=n, width=0.5 / (n - 1) ** 2)

    @classmethod
    def reference(cls, task: str) -> "ProMPConfig":
        """The reference implementation's conventions (h = 0.07), kept to reproduce the paper."""
        return cls(n_basis=_task_basis(task), width=0.07)

    def with_(self, **changes: object) -> "ProMPConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["joint_names"] = list(self.joint_names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ProMPConfig":
        known = {"n_basis", "width", "n_samples", "ridge", "joint_names"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ProMPConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ProMPConfig":
        return cls.from_dict(json.loads(text))


def _task_basis(task: str) -> int:
    try:
        return {"rtp": 8, "wpp": 10}[task]
    except KeyError:
        raise ValueError(f"task: expected 'rtp' or 'wpp', got {task!r}") from None
