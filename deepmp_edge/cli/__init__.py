"""The ``deepmp-edge`` command line: parse, call the Python API, print.

Each command group lives in its own module (``cli/plan.py``, ``cli/zoo.py``, ...) and registers
itself here; what they share (:func:`~deepmp_edge.cli.common.fail`, the exit codes, argument
parsers) is :mod:`deepmp_edge.cli.common`, so no command module imports this package. Nothing in
this module (or what it imports at start-up) may import torch: the training commands import the
``export`` package inside their functions, and the simulator, benchmark and rehearsal stacks are
imported by the commands that use them (so the cold start of ``plan`` does not load them).

Exit codes: 0 success; 1 internal error; 2 bad input or usage; 3 refused (unsafe, infeasible,
out of distribution) or verification failed. Commands raise the classes of
:mod:`deepmp_edge.core.errors`; :mod:`deepmp_edge.cli.errors` maps them to these codes in one place
(one stderr line; the traceback only under the global ``--debug``).
"""

from __future__ import annotations

import typer

from deepmp_edge import __version__
from deepmp_edge.cli import bench, dataset, gate, plan, rehearse, view, zoo
from deepmp_edge.cli.common import EXIT_BAD_INPUT, EXIT_ERROR, EXIT_OK, EXIT_REFUSED, fail
from deepmp_edge.cli.errors import MappedGroup
from deepmp_edge.core.camera import D435I
from deepmp_edge.core.robot import HOME, load_panda

__all__ = ["app", "main", "fail", "EXIT_OK", "EXIT_ERROR", "EXIT_BAD_INPUT", "EXIT_REFUSED"]

app = typer.Typer(
    name="deepmp-edge",
    help=(
        "Deep movement primitives for robotic breast palpation: datasets, model zoo, safe planning.\n\n"
        "Exit codes: 0 ok; 1 internal error; 2 bad input or usage; 3 refused or verification failed."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=MappedGroup,
)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", envvar="DEEPMP_EDGE_DEBUG",
        help="Print the full traceback of an error (default: one line on stderr). Env: DEEPMP_EDGE_DEBUG=1.",
    ),
) -> None:
    """Deep movement primitives for robotic breast palpation."""


@app.command()
def info() -> None:
    """Print the version, the robot model's files and limits, and the camera."""
    panda = load_panda()
    typer.echo(f"deepmp-edge {__version__}")
    typer.echo(f"robot URDF   {panda.visual_path}")
    typer.echo(f"home (rad)   {' '.join(f'{v:+.4f}' for v in HOME)}")
    for key, values in panda.limits.to_dict().items():
        typer.echo(f"{key:<12} {' '.join(f'{v:g}' for v in values)}")
    typer.echo(f"camera       {D435I}")


for _mod in (dataset, zoo, gate, plan, bench, rehearse, view):
    _mod.register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
