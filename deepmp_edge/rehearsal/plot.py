"""Force plots of a rehearsal (``deepmp-edge rehearse --plot``, ``plan --rehearse --plot``).

Three panels: the patch force over the whole plan (segments shaded, the force limit and the
controller's clip drawn), the force along each wedge path (peak per arc-length bin, from the
report's ``force_profile``), and, after a sweep, the worst patch force of every sweep case.
matplotlib is imported inside :func:`plot_rehearsal` (Agg backend, no display).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_rehearsal"]

_TASK_COLOUR = {"rtp": "#d9ead3", "wpp": "#cfe2f3", "transfer": "#f3f3f3"}


def plot_rehearsal(path: str | Path, report, title: str = "") -> Path:
    """Write the force figure of ``report`` (a :class:`~deepmp_edge.rehearsal.RehearsalReport`
    with its ``trace``) to ``path`` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    cfg, tr = report.config, report.trace
    if not tr:
        raise ValueError("plot_rehearsal: the report has no trace (a sweep case?)")
    f = np.asarray(tr["patch_force"], dtype=float)
    t = tr["dt"] * np.arange(len(f))
    panels = 3 if report.sweep else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 3.8), gridspec_kw={"width_ratios": [2.2, 1.4, 1.2][:panels]})
    ax = axes[0]
    for s in report.segments:
        ax.axvspan(s["t_start"], s["t_end"], color=_TASK_COLOUR.get(s["task"], "#eeeeee"), lw=0)
        ax.text((s["t_start"] + s["t_end"]) / 2, 0.98, s["task"], transform=ax.get_xaxis_transform(), ha="center",
                va="top", fontsize=6, rotation=90)
    ax.plot(t, f, color="#1f4e79", lw=0.8, label="patch force")
    ax.axhline(cfg["force_limit"], color="#c00000", ls="--", lw=1, label=f"limit {cfg['force_limit']:g} N")
    ax.axhline(cfg["contact_force_saturation"], color="#e69138", ls=":", lw=1,
               label=f"controller clip {cfg['contact_force_saturation']:g} N")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force of the skin on the patch (N)")
    ax.set_ylim(0, max(cfg["force_limit"] * 1.15, float(f.max()) * 1.05 if len(f) else 1.0))
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("patch force over the plan", fontsize=9)
    ax = axes[1]
    wedges = [s for s in report.segments if s.get("force_profile")]
    for k, s in enumerate(wedges):
        prof = np.asarray(s["force_profile"], dtype=float)
        ax.plot(prof[:, 0], prof[:, 1], lw=1.2, label=f"wedge {k + 1} (seg {s['index']})")
    ax.axhline(cfg["force_limit"], color="#c00000", ls="--", lw=1)
    ax.set_xlabel("arc length along the wedge path (mm)")
    ax.set_ylabel("peak force in the bin (N)")
    ax.set_ylim(0, cfg["force_limit"] * 1.15)
    ax.set_title("force along each wedge path", fontsize=9)
    if wedges:
        ax.legend(fontsize=6, loc="upper right")
    else:
        ax.text(0.5, 0.5, "no wedge path in this plan", transform=ax.transAxes, ha="center", fontsize=8)
    if report.sweep:
        ax = axes[2]
        cases = report.sweep["cases"]
        fs = sorted({c["stiffness_factor"] for c in cases})
        os_ = sorted({c["skin_offset_m"] for c in cases})
        grid = np.full((len(fs), len(os_)), np.nan)
        for c in cases:
            grid[fs.index(c["stiffness_factor"]), os_.index(c["skin_offset_m"])] = c["peak_patch_force"]
        im = ax.imshow(grid, cmap="OrRd", vmin=0, vmax=cfg["force_limit"], origin="lower", aspect="auto")
        for i in range(len(fs)):
            for j in range(len(os_)):
                bad = not next(c for c in cases if c["stiffness_factor"] == fs[i] and c["skin_offset_m"] == os_[j])["passed"]
                ax.text(j, i, f"{grid[i, j]:.1f}" + ("\n✗" if bad else ""), ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(os_)), [f"{1000 * o:+.0f}" for o in os_])
        ax.set_yticks(range(len(fs)), [f"x{v:g}" for v in fs])
        ax.set_xlabel("skin offset (mm)")
        ax.set_ylabel("silicone stiffness")
        ax.set_title("worst patch force per sweep case (N)", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.05)
    verdict = "PASSED" if report.passed else "REFUSED: " + ", ".join(c["rule"] for c in report.failed())
    fig.suptitle((title + "  " if title else "") + f"rehearsal {verdict}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
