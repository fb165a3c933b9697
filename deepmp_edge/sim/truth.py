"""Ground truth of a simulated scene: what a plan really does to the true phantom.

The planner sees only the rendered depth; these measure a plan against the simulator's analytic
phantom (its surface and patch-scale normal), so benchmarks and the demo check the planner
independently of its own perception.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.sim.demonstrations import wpp_end_radius
from deepmp_edge.sim.phantom import Phantom, patch_normal, surface_height

__all__ = ["true_depth", "true_contact_target", "wedge_truth", "CONTACT_RANGE"]

#: A contact counts as touching when it is this deep (metres) along the true normal.
CONTACT_RANGE = (0.0005, 0.008)


def true_depth(ph: Phantom, p: np.ndarray) -> np.ndarray:
    """Depth of points (P, 3) into the TRUE skin along its patch-scale normal, metres (P,)."""
    h = surface_height(ph, p[:, 0], p[:, 1])
    n = patch_normal(ph, p[:, 0], p[:, 1])
    return (h - p[:, 2]) * n[:, 2]


def true_contact_target(ph: Phantom, xy: np.ndarray, indentation: float) -> np.ndarray:
    """The true skin point above ``xy`` (2,) pressed ``indentation`` along its normal, (3,)."""
    x, y = np.array([xy[0]]), np.array([xy[1]])
    skin = np.array([xy[0], xy[1], float(surface_height(ph, x, y)[0])])
    return skin - indentation * patch_normal(ph, x, y)[0]


def wedge_truth(ph: Phantom, q: np.ndarray, indentation: float) -> dict:
    """What a wedge's 1 kHz joint trajectory ``q`` (K, 7) does on the true phantom.

    Returns
    -------
    dict with ``end_mm`` (final contact to the ideal wedge end in the wedge's own direction, by
    the dataset's end rule), ``contact_fraction`` (share of the path length touching the true
    skin, :data:`CONTACT_RANGE`), ``max_depth_mm`` (the contact point's deepest press into the
    true skin along its normal), ``length_mm`` and ``theta`` (its direction, rad)
    """
    p = forward_kinematics(np.asarray(q)[::10])[0]
    d = true_depth(ph, p)
    touching = (d >= CONTACT_RANGE[0]) & (d <= CONTACT_RANGE[1])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    frac = float((seg * (touching[1:] & touching[:-1])).sum() / max(seg.sum(), 1e-12))
    theta = float(np.arctan2(p[-1, 1] - ph.nipple[1], p[-1, 0] - ph.nipple[0]))
    rho = wpp_end_radius(ph, theta)
    ideal = true_contact_target(ph, ph.nipple[:2] + rho * np.array([np.cos(theta), np.sin(theta)]), indentation)
    return {"end_mm": 1000 * float(np.linalg.norm(p[-1] - ideal)), "contact_fraction": frac,
            "max_depth_mm": 1000 * float(d.max()), "length_mm": 1000 * float(seg.sum()), "theta": theta}
