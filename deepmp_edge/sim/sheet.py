"""A contact sheet of a dataset for a person to look at (matplotlib, no display needed).

Top: sample images with the landmark marked; where ``meta/`` exists its ground-truth pixel
(green ring), and always the end of the demonstrated trajectory (forward kinematics of the last
sample projected through the home camera, red cross; for WPP the recorded target pixel).
Bottom: the trajectories' end points over the table in the base frame (with the RTP regions,
the camera's view and the robot base), and the per-group sample counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import D435I, backproject, camera_extrinsics, project, transform_points
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.sim.demonstrations import RTP_REGIONS, WPP_CONFIGURATIONS
from deepmp_edge.sim.layout import Dataset, detect_kind, load_dataset
from deepmp_edge.sim.phantom import Phantom

__all__ = ["contact_sheet", "default_config"]


def default_config(kind: str) -> ProMPConfig:
    """The zoo's default ProMP space for a dataset kind."""
    return ProMPConfig.for_task("wpp" if kind == "wpp" else "rtp")


def contact_sheet(data: Dataset | str | Path, out: str | Path, n_images: int = 12, seed: int = 0) -> Path:
    """Draw the contact sheet of a dataset (a loaded :class:`Dataset` or a directory) to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Ellipse

    ds = data if isinstance(data, Dataset) else load_dataset(data, default_config(detect_kind(data)), load_depth=False)
    ends = np.array([forward_kinematics(q[-1])[0] for q in ds.trajectories])  # [B, 3]
    ext_inv = np.linalg.inv(camera_extrinsics())
    uv_end = project(transform_points(ext_inv, ends), D435I)
    rng = np.random.default_rng(seed)
    # images: spread over groups, then random
    order = []
    groups = list(dict.fromkeys(ds.groups.tolist()))
    per = max(1, n_images // max(1, len(groups)))
    for g in groups:
        idx = np.flatnonzero(ds.groups == g)
        order += rng.permutation(idx)[:per].tolist()
    order = order[:n_images]
    cols = 4
    rows = int(np.ceil(len(order) / cols))
    fig = plt.figure(figsize=(16, 3.2 * rows + 5.5))
    gs = fig.add_gridspec(rows + 2, cols, height_ratios=[1] * rows + [0.9, 0.9])
    for k, i in enumerate(order):
        ax = fig.add_subplot(gs[k // cols, k % cols])
        ax.imshow(ds.images[i])
        scale = np.array([ds.images.shape[2] / D435I.width, ds.images.shape[1] / D435I.height])
        m = ds.meta[i] or {}
        if ds.kind == "wpp":
            ax.plot(*ds.targets[i], "x", color="red", ms=9, mew=2)
        else:
            ax.plot(*(uv_end[i] * scale), "x", color="red", ms=9, mew=2)
        if "target_pixel" in m and ds.kind != "wpp":
            ax.plot(*(np.asarray(m["target_pixel"]) * scale), "o", mfc="none", mec="lime", ms=12, mew=1.5)
        title = ds.ids[i] + (f"  path {ds.paths[i]}" if ds.paths is not None else "")
        ax.set_title(f"{title}  ({len(ds.trajectories[i])} samples)", fontsize=9)
        ax.axis("off")
    from matplotlib.lines import Line2D  # the image markers' legend, above the sample images

    marks = [Line2D([], [], marker="x", color="red", ls="", ms=9, mew=2,
                    label="recorded WPP target pixel" if ds.kind == "wpp" else "demonstration end (FK of its last sample, projected)")]
    if ds.kind != "wpp" and any("target_pixel" in (m or {}) for m in ds.meta):
        marks.append(Line2D([], [], marker="o", mfc="none", mec="lime", ls="", ms=12, mew=1.5, label="ground-truth target pixel (meta/)"))
    fig.legend(handles=marks, loc="upper center", ncol=len(marks), fontsize=10, frameon=False, bbox_to_anchor=(0.5, 1.0))
    ax = fig.add_subplot(gs[rows:, :2])
    corners = np.array([(0, 0), (D435I.width - 1, 0), (D435I.width - 1, D435I.height - 1), (0, D435I.height - 1)], float)
    view = transform_points(camera_extrinsics(), backproject(corners, np.full(4, camera_extrinsics()[2, 3]), D435I))
    ax.fill(view[:, 1], view[:, 0], color="0.93", label="camera view")
    if ds.kind == "rtp-rgbd":
        for r in RTP_REGIONS.values():
            ax.add_patch(Circle((r.centre[1], r.centre[0]), r.radius, fill=False, ls="--", color="0.4"))
            ax.text(r.centre[1], r.centre[0] + r.radius + 0.01, r.name, ha="center")
    if ds.kind == "wpp":
        for c, (x, y, yaw) in WPP_CONFIGURATIONS.items():
            ph = Phantom(x, y, yaw)
            ax.add_patch(Ellipse((y, x), 2 * ph.semi_b, 2 * ph.semi_a, angle=-np.degrees(yaw), fill=False, color="0.4"))
            ax.text(y, x + 0.08, c, ha="center")
    for g in groups:
        sel = ds.groups == g
        ax.scatter(ends[sel, 1], ends[sel, 0], s=10, label=f"{g} end points")
    ax.plot(0, 0, "ks")
    ax.text(0.015, 0.0, "robot base", va="center", ha="right")
    ax.set_xlabel("base y (m)")
    ax.set_ylabel("base x (m)")
    ax.invert_xaxis()  # as seen from above, looking along +x
    ax.set_aspect("equal")
    ax.set_ylim(-0.05, 0.8)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("trajectory end points over the table (tactile contact, base frame)")
    ax = fig.add_subplot(gs[rows:, 2:])
    labels, counts = np.unique(ds.groups, return_counts=True)
    ax.bar(labels, counts, color="tab:blue")
    for x, c in zip(labels, counts):
        ax.text(x, c, str(c), ha="center", va="bottom")
    lengths = [len(t) for t in ds.trajectories]
    ax.set_title(f"{ds.kind}: {len(ds)} samples, trajectory length {min(lengths)}-{max(lengths)}")
    ax.set_ylabel("samples per " + {"rtp-rgbd": "region", "wpp": "configuration"}.get(ds.kind, "group"))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
