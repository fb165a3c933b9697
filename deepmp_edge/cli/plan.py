"""``deepmp-edge plan`` and ``deepmp-edge demo``: thin layers over :class:`deepmp_edge.Planner`.

Contract of ``plan`` (exit codes mapped in :mod:`deepmp_edge.cli.errors`): every argument and
output path is checked before any work (``--out``/``--plot`` distinct, not a folder, in an
existing writable folder, not an input); the plan and the plot are staged as temporary files and
renamed together only once the whole plan succeeded, so a failure writes and replaces nothing.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from deepmp_edge.cli.common import parse_floats
from deepmp_edge.core.errors import InputError
from deepmp_edge.io.inputs import ENCODINGS, read_depth, read_image
from deepmp_edge.io.outputs import Staged, check_outputs
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.plan_file import concatenate, plans_document, plans_json
from deepmp_edge.planning.planner import Planner
from deepmp_edge.planning import plot as plan_plot  # looked up at call time (tests replace plot_plan)
from deepmp_edge.safety.plan_bag import require_rosbags, write_plan_bag

#: Tasks of ``plan --task``.
PLAN_TASKS = ("rtp", "wpp", "exam")


def _summary(plan) -> str:
    rep = plan.safe.report
    c = plan.contact_end * 1000
    lines = [
        f"{plan.task.upper()} plan by {plan.model_id}: {'SAFE' if rep.passed else 'REFUSED'}",
        f"  duration        {plan.duration:.2f} s at 1 kHz ({len(plan.safe.t)} points)",
        f"  contact point   ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm in the base frame",
    ]
    if plan.ood_score is not None:
        lines.append(f"  OOD score       {plan.ood_score:.5f} (threshold {plan.ood_threshold:.5f})")
    for chk in rep.checks:
        if "clearance" in chk.name or "indentation" in chk.name:
            lines.append(f"  {chk.name:<15} {chk.value:.4g} (limit {chk.limit:.4g}) {'ok' if chk.passed else 'FAIL'}")
    return "\n".join(lines)


def plan_command(
    image: Path = typer.Argument(..., help="Colour image (PNG or JPEG, 640x480) from the wrist camera at the home pose."),
    depth: Path = typer.Argument(..., help="Depth image (.npy, 480x640): float metres (0/NaN/Inf invalid, ROS REP 118) "
                                           "or uint16 millimetres (0 invalid)."),
    model: str = typer.Option("cnn_residual", help="Zoo model: cnn_residual, cnn, fc, pointnet, ddmp."),
    task: str = typer.Option("rtp", help="rtp (home -> nipple), wpp (wedge path) or exam (RTP + 7 wedges)."),
    target: Optional[str] = typer.Option(None, help="WPP target pixel 'U,V' in the 256x256 network image (pixels)."),
    path: Optional[int] = typer.Option(None, help="WPP wedge path 1-7, relative to the detected nipple."),
    start: Optional[str] = typer.Option(
        None, help="The robot's MEASURED joint state 'q1,...,q7' in rad (e.g. from /joint_states). Default: "
                   "HOME for rtp/exam (a warning is printed); for wpp the contact at the detected nipple "
                   "where the reach would end (a wedge starts at the nipple)."),
    encoding: str = typer.Option("rgb8", help="Channel order of the image file: rgb8 (a normal PNG/JPEG) or bgr8 "
                                              "(channels saved swapped)."),
    out: Path = typer.Option(Path("plan.json"), help="Where to write the plan (atomically, mode 0644); with "
                                                     "--format ros2-bag a new folder."),
    fmt: str = typer.Option("json", "--format", help="json (a ROS 2 JointTrajectory with its metadata beside it) or "
                                                     "ros2-bag (a rosbag2 folder: /deepmp_edge/plan and "
                                                     "/deepmp_edge/plan_metadata); verify-plan reads both."),
    plot: Optional[Path] = typer.Option(None, help="Also draw the plan into this PNG (written only with the plan)."),
    threads: Optional[int] = typer.Option(None, min=1, help="onnxruntime intra-op threads (>= 1; default: its own)."),
    zoo: Optional[Path] = typer.Option(None, help="Zoo folder (default: the committed zoo; env DEEPMP_EDGE_ZOO)."),
    allow_partial: bool = typer.Option(False, "--allow-partial", help="exam: write the plan even when a wedge path "
                                                                      "is left out (default: refuse, exit 3)."),
    no_conditioning: bool = typer.Option(False, "--no-conditioning", help="The paper's pure-model setting: the "
                                         "network's trajectory through the safety stage only, no measured "
                                         "via-points and no task checks (rtp, wpp)."),
    rehearse: bool = typer.Option(False, "--rehearse", help="A seventh stage: execute the plan in MuJoCo against a "
                                  "soft phantom made from the depth (Franka-like impedance control, compliant and "
                                  "force-limited along the finger axis near the skin) across the robustness sweep "
                                  "(stiffness x0.5-x2, skin offset -3..+3 mm) and refuse it (exit 3, nothing written) "
                                  "when a rehearsal rule fails in any case: patch force, other-link contact, tracking, "
                                  "torque. With --plot also PLOT-forces.png. Needs the 'sim' extra (pip install "
                                  "'deepmp-edge[sim]')."),
    timings: bool = typer.Option(False, "--timings", help="Record the stage durations (ms) in the file's optional "
                                                          "'timings' field (the file is otherwise deterministic)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Plan a verified, timed trajectory from one RGB-D frame.

    Example: deepmp-edge plan frame.png depth.npy --start 0,-0.785,0,-2.356,0,1.571,0.785 --out plan.json

    Exit codes: 0 safe plan written; 2 bad input or usage; 3 refused (unsafe, infeasible, out of
    distribution). A refused or failed run writes and replaces no file.
    """
    # everything the caller gave is checked before any work
    if task not in PLAN_TASKS:
        raise InputError(f"--task: expected one of {', '.join(PLAN_TASKS)}, got {task!r}")
    if encoding not in ENCODINGS:
        raise InputError(f"--encoding: expected one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if fmt not in ("json", "ros2-bag"):
        raise InputError(f"--format: expected json or ros2-bag, got {fmt!r}")
    check_outputs({"--out": out, "--plot": plot}, inputs=(image, depth), suffixes={"--plot": (".png",)},
                  new_folders=("--out",) if fmt == "ros2-bag" else ())
    if fmt == "ros2-bag":
        require_rosbags()
    start_state = None if start is None else np.array(parse_floats(start, 7, "--start"))
    tgt = None if target is None else np.array(parse_floats(target, 2, "--target"))
    if task != "wpp" and (target is not None or path is not None):
        raise InputError("--target and --path apply to --task wpp only")
    if task == "exam" and no_conditioning:
        raise InputError("--no-conditioning applies to --task rtp or wpp (an exam needs its task checks)")
    if allow_partial and task != "exam":
        raise InputError("--allow-partial applies to --task exam only")

    planner = Planner(model=model, zoo_dir=zoo, threads=threads)
    intr = planner.intrinsics("rtp")
    img = read_image(image, intr, encoding=encoding)
    dep = read_depth(depth, intr)
    if task == "exam":
        exam = plan_exam(planner, img, dep, start_state=start_state, allow_partial=allow_partial)
        plans, skipped = exam.segments, exam.skipped
    else:
        plans = [planner.plan(img, dep, task=task, target=tgt, path=path, start_state=start_state,
                              conditioning=not no_conditioning)]
        skipped = []

    rehearsal = None
    if rehearse:  # before anything is written: a refused rehearsal leaves no file
        from deepmp_edge.rehearsal import rehearse_plan  # its 40 ms import stays off plan's cold start

        timeline, segs = concatenate(plans) if len(plans) > 1 else (plans[0].safe, None)
        rehearsal = rehearse_plan(timeline, depth=dep, segments=segs, sweep=True)  # every sweep case must pass

    summary = exam.summary() if task == "exam" else None
    # a JSON file straight from the trajectory arrays (the bytes of plan_json(plans_document(...)));
    # the bag from the document's dict
    data = plans_json(plans, skipped, timings=timings, exam=summary) if fmt == "json" else None
    doc = plans_document(plans, skipped, timings=timings, exam=summary) if fmt == "ros2-bag" else None
    with Staged() as st:  # nothing is renamed into place unless every output was made
        if fmt == "json":
            st.write_bytes(out, data)
        if plot is not None:
            plan_plot.plot_plan(st.temp(plot), img, plans, depth=dep)
            if rehearsal is not None:  # the rehearsal's force panels beside the plan's: PLOT-forces.png
                from deepmp_edge.rehearsal.plot import plot_rehearsal

                plot_rehearsal(st.temp(plot.with_name(plot.stem + "-forces.png")), rehearsal)
        if fmt == "ros2-bag":  # the bag is renamed into place whole; then the plot
            write_plan_bag(out, doc)
        st.commit()
    if start is None and task in ("rtp", "exam"):  # after success: a failure prints its one line only
        typer.echo("warning: no --start given: planned from HOME; on a robot pass its measured joint state",
                   err=True)
    if as_json:
        typer.echo(json.dumps({"out": str(out), "segments": [p.extra() | {"duration": p.duration} for p in plans],
                               "skipped": skipped}))
    else:
        for p in plans:
            typer.echo(_summary(p))
        for s in skipped:
            typer.echo(f"wedge path {s['path']} left out: {s['reason']}")
        if task == "exam":
            typer.echo(f"exam: {len(exam.wedges)} of 7 wedge paths, {100 * exam.coverage:.0f} % of the skin within "
                       "10 mm of a palpated path")
        typer.echo(f"written {out}" + (f" and {plot}" if plot else ""))


def demo_command(
    out: Path = typer.Option(Path("out/demo"), help="Folder for the scene, plans and plots."),
    seed: int = typer.Option(7, help="Seed of the simulated scenes."),
    model: str = typer.Option("cnn_residual", help="Zoo model to plan with."),
) -> None:
    """Simulate one scene of each task with the dataset renderer and plan it: the embedded default.

    Example: deepmp-edge demo --out out/demo --seed 7
    """
    from deepmp_edge.demo import run_demo  # the demo's simulator stays off plan's cold start

    for line in run_demo(out, seed=seed, model=model):
        typer.echo(line)


def register(app: typer.Typer) -> None:
    app.command("plan")(plan_command)
    app.command("demo")(demo_command)
