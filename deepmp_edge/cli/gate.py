"""``deepmp-edge verify-plan``: re-run the independent safety verification (stage 6) on a plan file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli import EXIT_BAD_INPUT, EXIT_REFUSED, fail


def register(app: typer.Typer) -> None:
    app.command("verify-plan")(verify_plan_cmd)


def _verify_exam(d: dict, scene, cfg):
    """Verify every segment of an examination on its own, each from its recorded start state."""
    import numpy as np

    from deepmp_edge.safety import SafetyReport, verify_plan

    combined = SafetyReport("exam", cfg.to_dict(), d["safety_report"].get("start_state", []))
    for k, seg in enumerate(d["segments"]):
        pts = d["points"][seg["start_index"] : seg["end_index"] + 1]
        t = np.array([p["time_from_start"]["secs"] + 1e-9 * p["time_from_start"]["nsecs"] for p in pts])
        q = np.array([p["positions"] for p in pts])
        rec = seg["safety_report"]
        part = SafetyReport(rec["task"], cfg.to_dict(), rec["start_state"])
        verify_plan((t - t[0], q), scene, rec["task"], cfg, np.asarray(rec["start_state"]), part)
        for c in part.checks:
            combined.add(f"seg{k:02d}.{c.name}", c.value, c.limit, c.passed, c.detail)
    combined.passed = True
    return combined


def verify_plan_cmd(
    plan: Path = typer.Argument(..., help="Plan JSON written by the planner (JointTrajectory layout)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Depth image (.npy, 480x640 metres) for the phantom; "
                                         "without it only the table at z = 0 is checked."),
    config: Optional[Path] = typer.Option(None, "--config", help="SafetyConfig JSON (default: the plan's recorded one)."),
    as_json: bool = typer.Option(False, "--json", help="Print the verification report as JSON."),
) -> None:
    """Re-check a plan at 1 kHz with pinocchio + coal. Exit 0 verified, 2 bad input, 3 refused."""
    import numpy as np

    from deepmp_edge.safety import (
        PlanRefused,
        SafetyConfig,
        SafetyReport,
        Scene,
        read_plan,
        scene_from_depth,
        verify_plan,
    )
    from deepmp_edge.core.camera import D435I, camera_extrinsics
    from deepmp_edge.core.validate import InputError
    from deepmp_edge.io.files import load_npy

    try:
        d = read_plan(plan)
        rec = d["safety_report"]
        cfg = SafetyConfig.load(config) if config else SafetyConfig.from_dict(rec["config"])
        start = np.asarray(rec.get("start_state", []), dtype=float)
        if start.shape != (7,):
            raise InputError(f"{plan}: safety_report.start_state: expected 7 numbers")
        if depth is not None:
            scene = scene_from_depth(load_npy(depth, what="depth"), D435I, camera_extrinsics())
        else:
            scene = Scene(0.0, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), source="table only")
    except (InputError, ValueError) as exc:
        raise fail(str(exc), EXIT_BAD_INPUT) from None
    report = SafetyReport(rec["task"], cfg.to_dict(), start.tolist())
    try:
        if rec["task"] == "exam":
            report = _verify_exam(d, scene, cfg)
        else:
            verify_plan(d, scene, rec["task"], cfg, start, report)
        code = 0
    except PlanRefused as exc:
        report, code = exc.report, EXIT_REFUSED
    except ValueError as exc:
        raise fail(f"{plan}: {exc}", EXIT_BAD_INPUT) from None
    if as_json:
        typer.echo(json.dumps(report.to_dict(), indent=1))
    else:
        typer.echo(report.summary())
        if depth is None:
            typer.echo("note: no --depth given; phantom clearance and contact rules were not checked")
    if code:
        if not as_json:
            typer.echo(f"error: {report.reason}", err=True)
        raise typer.Exit(code)
