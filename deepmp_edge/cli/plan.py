"""``deepmp-edge plan`` and ``deepmp-edge demo``: thin layers over :class:`deepmp_edge.Planner`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli import EXIT_BAD_INPUT, EXIT_REFUSED, fail


def _parse_floats(text: str, n: int, name: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise fail(f"{name}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise fail(f"{name}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


def _summary(plan, out: Path | None) -> str:
    rep = plan.safe.report
    c = plan.contact_end * 1000
    lines = [
        f"{plan.task.upper()} plan by {plan.model_id}: {'SAFE' if rep.passed else 'REFUSED'}",
        f"  duration        {plan.duration:.2f} s at 1 kHz ({len(plan.safe.t)} points)",
        f"  contact point   ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm in the base frame",
        f"  OOD score       {plan.ood_score:.5f} (threshold {plan.ood_threshold:.5f})",
    ]
    for chk in rep.checks:
        if "clearance" in chk.name or "indentation" in chk.name:
            lines.append(f"  {chk.name:<15} {chk.value:.4g} (limit {chk.limit:.4g}) {'ok' if chk.passed else 'FAIL'}")
    if out is not None:
        lines.append(f"  written         {out}")
    return "\n".join(lines)


def plan_command(
    image: Path = typer.Argument(..., help="RGB image from the wrist camera at the home pose (PNG)."),
    depth: Path = typer.Argument(..., help="Depth image (.npy, float metres or uint16 mm), same size."),
    model: str = typer.Option("cnn_residual", help="Zoo model: cnn_residual, cnn, fc, pointnet, ddmp."),
    task: str = typer.Option("rtp", help="rtp (home -> nipple), wpp (wedge path) or exam (RTP + 7 wedges)."),
    target: Optional[str] = typer.Option(None, help="WPP target pixel 'U,V' in the 256x256 network image."),
    path: Optional[int] = typer.Option(None, help="WPP wedge path 1-7, relative to the detected nipple."),
    start: Optional[str] = typer.Option(None, help="Current joint state 'q1,...,q7' (default: home / nipple)."),
    out: Path = typer.Option(Path("plan.json"), help="Where to write the plan (atomically)."),
    plot: Optional[Path] = typer.Option(None, help="Also draw the plan into this PNG."),
    threads: Optional[int] = typer.Option(None, help="onnxruntime intra-op threads."),
    zoo: Optional[Path] = typer.Option(None, help="Zoo folder (default: the committed zoo)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Plan a verified, timed trajectory from one RGB-D frame.

    Exit codes: 0 safe plan written; 2 bad input or usage; 3 refused (unsafe, infeasible, out of
    distribution). A refused or failed run writes no file.
    """
    import numpy as np

    from deepmp_edge.planning.perception import DetectionError
    from deepmp_edge.planning.planner import OutOfDistribution, Planner
    from deepmp_edge.core.robot import IKError
    from deepmp_edge.core.validate import InputError
    from deepmp_edge.io.zoo import ZooError

    from deepmp_edge import safety

    try:
        planner = Planner(model=model, zoo_dir=zoo, threads=threads)
        intr = planner.intrinsics("rtp")
        from deepmp_edge.io.inputs import read_depth, read_image

        img = read_image(image, intr)
        dep = read_depth(depth, intr)
        start_state = None if start is None else np.array(_parse_floats(start, 7, "start"))
        tgt = None if target is None else np.array(_parse_floats(target, 2, "target"))
        if task == "exam":
            from deepmp_edge.planning.exam import plan_exam

            plans, skipped = plan_exam(planner, img, dep)
        else:
            plans, skipped = [planner.plan(img, dep, task=task, target=tgt, path=path, start_state=start_state)], []
    except (InputError, ValueError) as exc:
        raise fail(str(exc), EXIT_BAD_INPUT) from None
    except OutOfDistribution as exc:
        raise fail(f"refused: {exc}", EXIT_REFUSED) from None
    except safety.PlanRefused as exc:
        raise fail(f"refused: {exc}", EXIT_REFUSED) from None
    except (DetectionError, IKError) as exc:
        raise fail(f"refused: {exc}", EXIT_REFUSED) from None
    except ZooError as exc:  # a missing or tampered model file: nothing may be planned with it
        raise fail(f"refused: {exc}", EXIT_REFUSED) from None

    from deepmp_edge.planning.plan_file import write_plans

    write_plans(out, plans, skipped)
    if plot is not None:
        from deepmp_edge.planning.plot import plot_plan

        plot_plan(plot, img, plans)
    if as_json:
        typer.echo(json.dumps({"out": str(out), "segments": [p.extra() | {"duration": p.duration} for p in plans],
                                "skipped": skipped}))
    else:
        for p in plans:
            typer.echo(_summary(p, None))
        for s in skipped:
            typer.echo(f"wedge path {s['path']} left out: {s['reason']}")
        typer.echo(f"written {out}" + (f" and {plot}" if plot else ""))


def demo_command(
    out: Path = typer.Option(Path("out/demo"), help="Folder for the scene, plans and plots."),
    seed: int = typer.Option(7, help="Seed of the simulated scenes."),
    model: str = typer.Option("cnn_residual", help="Zoo model to plan with."),
) -> None:
    """Simulate one scene of each task with the dataset renderer and plan it: the embedded default."""
    from deepmp_edge.demo import run_demo

    try:
        lines = run_demo(out, seed=seed, model=model)
    except Exception as exc:  # a demo that fails must say why in one line
        raise fail(f"demo failed: {type(exc).__name__}: {exc}", 1) from None
    for line in lines:
        typer.echo(line)


def register(app: typer.Typer) -> None:
    app.command("plan")(plan_command)
    app.command("demo")(demo_command)
