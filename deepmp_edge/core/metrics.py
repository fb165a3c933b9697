"""The paper's accuracy metrics (numpy only), shared by the zoo and the benchmarks.

AveMSE
    Mean over time, joints and samples of the squared joint error, rad^2.
AveED
    Mean Euclidean distance, in mm, between the predicted and the true position of the tactile
    contact frame at the last sample t = T (Panda forward kinematics).

Ground truth is the ProMP reconstruction Phi theta_gt of each demonstration at T samples
(docs/facts.md section 1); both are reported per group (region A-D for RTP, phantom configuration
I-IV for WPP) and over all samples.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.robot import CONTACT_FRAME, forward_kinematics
from deepmp_edge.core.validate import as_array

__all__ = ["squared_errors", "end_distances_mm", "group_metrics"]


def _pair(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = as_array("pred", pred, ndim=3)
    t = as_array("truth", truth, shape=p.shape)
    if p.shape[2] != 7:
        raise ValueError(f"pred: expected 7 joint columns, got shape {p.shape}")
    return p, t


def squared_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-sample mean squared joint error, rad^2.

    Parameters
    ----------
    pred, truth : array, shape (B, T, 7)

    Returns
    -------
    mse : array, shape (B,)
    """
    p, t = _pair(pred, truth)
    return ((p - t) ** 2).mean(axis=(1, 2))


def end_distances_mm(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-sample distance of the contact frame at t = T, mm.

    Parameters
    ----------
    pred, truth : array, shape (B, T, 7)

    Returns
    -------
    ed : array, shape (B,)
    """
    p, t = _pair(pred, truth)
    pos_p, _ = forward_kinematics(p[:, -1, :], CONTACT_FRAME)
    pos_t, _ = forward_kinematics(t[:, -1, :], CONTACT_FRAME)
    return 1000.0 * np.linalg.norm(pos_p - pos_t, axis=1)


def group_metrics(pred: np.ndarray, truth: np.ndarray, groups: np.ndarray) -> dict:
    """AveMSE and AveED per group and overall.

    Parameters
    ----------
    pred, truth : array, shape (B, T, 7)
    groups : array of str, shape (B,)

    Returns
    -------
    dict
        ``{"test": {group: {"ave_mse", "ave_ed_mm", "n"}}, "overall": {"ave_mse", "ave_ed_mm", "n"}}``
        (groups sorted, Roman numerals I-IV in numeric order).
    """
    g = np.asarray(groups).astype(str)
    mse = squared_errors(pred, truth)
    if g.shape != mse.shape:
        raise ValueError(f"groups: expected shape {mse.shape}, got {g.shape}")
    ed = end_distances_mm(pred, truth)

    def summary(mask: np.ndarray) -> dict:
        return {"ave_mse": float(mse[mask].mean()), "ave_ed_mm": float(ed[mask].mean()), "n": int(mask.sum())}

    order = {"I": 1, "II": 2, "III": 3, "IV": 4}
    names = sorted(np.unique(g), key=lambda s: (order.get(s, 0), s))
    return {"test": {k: summary(g == k) for k in names}, "overall": summary(np.ones(len(g), dtype=bool))}
