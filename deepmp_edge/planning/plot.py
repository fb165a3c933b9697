"""Pictures of plans for people: the camera image with the contact path, joints over time.

Matplotlib is imported inside the functions (Agg backend, no display), so the planner's import
time does not pay for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from deepmp_edge.core.camera import D435I, Intrinsics, camera_extrinsics, project, transform_points
from deepmp_edge.core.promp import ProMPDistribution, marginal
from deepmp_edge.core.robot import forward_kinematics, load_panda

__all__ = ["plot_plan"]

SEGMENT_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")


def plot_plan(
    path: str | Path,
    image: np.ndarray,
    plans: Sequence[object],
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
) -> Path:
    """Draw plans into a PNG: image with projected contact paths, 7 joints with band and limits.

    Parameters
    ----------
    image : array, shape (H, W, 3), uint8, the input frame at the home pose
    plans : sequence of planner.Plan (one per segment, executed in order)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ext = camera_extrinsics() if extrinsics is None else extrinsics
    lim = load_panda().limits
    fig = plt.figure(figsize=(15, 7.5), dpi=100)
    grid = fig.add_gridspec(4, 4, width_ratios=[2.2, 1, 1, 0.02], wspace=0.35, hspace=0.55)
    ax_img = fig.add_subplot(grid[:, 0])
    ax_img.imshow(image)
    ax_img.set_axis_off()
    joint_axes = [fig.add_subplot(grid[j % 4, 1 + j // 4]) for j in range(7)]
    offset = 0.0
    for k, plan in enumerate(plans):
        colour = SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)]
        safe = plan.safe
        pos, _ = forward_kinematics(safe.q[:: max(1, len(safe.q) // 300)])
        uv = project(transform_points(np.linalg.inv(ext), pos), intr)
        label = f"{plan.task.upper()} {plan.model_id} ({plan.duration:.1f} s)"
        ax_img.plot(uv[:, 0], uv[:, 1], "-", color=colour, lw=2, label=label)
        ax_img.plot(uv[-1, 0], uv[-1, 1], "o", color=colour, ms=6, mec="white")
        dist = ProMPDistribution(mean=np.asarray(safe.weights), cov=plan.weight_cov, config=plan.promp)
        mean, cov = marginal(dist)
        std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))  # [T, 7]
        z = np.asarray(safe.s)  # the ProMP phase of every executed sample
        zt = np.linspace(0, 1, len(mean))
        t = safe.t + offset
        for j, ax in enumerate(joint_axes):
            m = np.interp(z, zt, mean[:, j])
            s = np.interp(z, zt, std[:, j])
            ax.fill_between(t, m - 2 * s, m + 2 * s, color=colour, alpha=0.18, lw=0)
            ax.plot(t, safe.q[:, j], color=colour, lw=1.5)
        offset = t[-1]
    for j, ax in enumerate(joint_axes):
        ax.axhline(lim.lower[j], color="k", ls="--", lw=0.8)
        ax.axhline(lim.upper[j], color="k", ls="--", lw=0.8)
        ax.set_title(f"joint {j + 1} (rad)", fontsize=9)
        ax.tick_params(labelsize=7)
        lo, hi = ax.get_ylim()
        ax.set_ylim(max(lo, lim.lower[j] - 0.2), min(hi, lim.upper[j] + 0.2))
        if j % 4 == 3 or j == 6:
            ax.set_xlabel("time (s)", fontsize=8)
    ax_img.legend(loc="lower left", fontsize=8, framealpha=0.8)
    ax_img.set_title("contact path projected into the home image", fontsize=10)
    fig.suptitle("deepmp-edge plan: joints with the model's 2-sigma band and the joint limits (dashed)", fontsize=11)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return out
