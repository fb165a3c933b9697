"""``deepmp-edge verify-plan``: the last gate before a motor (:mod:`deepmp_edge.safety.gate`).

The file is judged by the installed safety config (or ``--config``), never by the one it
records, in the scene of ``--depth`` read by the same loader as ``plan``; without a depth image
the command refuses to run unless ``--table-only`` is given, and then says what it did not check.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli.common import parse_floats
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.errors import InputError
from deepmp_edge.io.inputs import read_depth
from deepmp_edge.safety import SafetyConfig, scene_from_depth
from deepmp_edge.safety.gate import GateRefused, gate_plan_file
from deepmp_edge.safety.skin import contact_skin_from_depth


def register(app: typer.Typer) -> None:
    app.command("verify-plan")(verify_plan_cmd)


def verify_plan_cmd(
    plan: Path = typer.Argument(..., help="Plan file written by 'deepmp-edge plan' (JSON)."),
    depth: Optional[Path] = typer.Option(
        None, "--depth", help="Depth image of the scene (.npy, 480x640; float metres with 0/NaN invalid, or uint16 "
                              "millimetres), read exactly as 'plan' reads it."),
    table_only: bool = typer.Option(
        False, "--table-only", help="Check against the table plane alone (no depth): phantom clearance, indentation "
                                    "and contact rules are then NOT checked, and the report says so."),
    config: Optional[Path] = typer.Option(
        None, "--config", help="SafetyConfig JSON to judge by (default: the installed safety/defaults.json; never "
                               "the config recorded in the file)."),
    start: Optional[str] = typer.Option(
        None, help="The robot's measured joint state 'q1,...,q7' (rad); the plan must start there."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Re-check a plan file at 1 kHz before it is executed (pinocchio + coal, independent of the planner).

    Example: deepmp-edge verify-plan plan.json --depth depth.npy --start 0,-0.785,0,-2.356,0,1.571,0.785

    Exit codes: 0 verified; 2 bad input or usage; 3 refused (the first failed check on stderr).
    """
    if depth is None and not table_only:
        raise InputError("give --depth DEPTH.npy (the scene the plan runs in) or, explicitly, --table-only")
    if depth is not None and table_only:
        raise InputError("--depth and --table-only exclude each other")
    cfg = SafetyConfig.load(config)  # the installed defaults unless --config
    s0 = None if start is None else parse_floats(start, 7, "--start")
    d = None if depth is None else read_depth(depth, D435I)
    scene = None if d is None else scene_from_depth(d, D435I, camera_extrinsics())
    skin = None if scene is None else contact_skin_from_depth(d, D435I, camera_extrinsics(), scene)
    result = gate_plan_file(plan, scene, cfg, start_state=s0, skin=skin)
    result.notes.insert(0, f"judged by {'the installed safety config' if config is None else config} "
                           f"(never the config recorded in the file)")
    rep = result.report
    if as_json:
        typer.echo(json.dumps(rep.to_dict() | {"notes": result.notes}, indent=1))
    else:
        typer.echo(rep.summary())
        for note in result.notes:
            typer.echo(f"note: {note}")
    if not result.passed:
        raise GateRefused(rep.reason.removeprefix("gate: "), rep)
