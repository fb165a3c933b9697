"""``deepmp-edge view``: a plan file as a self-contained, offline 3-D page (robot, phantom, path)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from deepmp_edge.core.camera import D435I
from deepmp_edge.io.inputs import read_depth
from deepmp_edge.io.outputs import check_outputs
from deepmp_edge.planning.view import write_view
from deepmp_edge.safety.plan_io import read_plan

__all__ = ["register"]


def view_command(
    plan: Path = typer.Argument(..., help="Plan file written by `deepmp-edge plan` (JSON)."),
    out: Path = typer.Option(Path("plan.html"), "--out", "-o", help="HTML page to write (one file, about 5 MB: plotly.js is inlined, nothing is fetched when it is opened)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Depth image the plan was made from (.npy, float metres or uint16 mm, 640x480): draws the measured phantom and table (default: robot and path only)."),
    frames: int = typer.Option(240, "--frames", min=2, max=2000, help="Plan samples the slider and play button step through (evenly spaced in time)."),
) -> None:
    """Write a 3-D page of a plan: the Panda's links moving, the phantom measured from the depth, the contact path coloured by time, the nipple and target markers; a slider scrubs, play runs it in real time.

    Open the page in any browser, offline; add #t=SECONDS to its address to open it at that time.

    Example: deepmp-edge view plan.json --depth frame.npy --out plan.html

    Exit codes: 0 written; 2 bad input (unreadable plan or depth).
    """
    check_outputs({"--out": out}, inputs=tuple(p for p in (plan, depth) if p is not None), suffixes={"--out": (".html", ".htm")})
    d = read_plan(plan)
    dep = None if depth is None else np.asarray(read_depth(depth, D435I))
    written = write_view(out, d, dep, max_frames=frames)
    typer.echo(f"written {written} ({written.stat().st_size / 1e6:.1f} MB)")


def register(app: typer.Typer) -> None:
    """Add ``view`` to the ``deepmp-edge`` app."""
    app.command("view")(view_command)
