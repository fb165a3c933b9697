"""The one place where the CLI turns exceptions into exit codes and a single stderr line.

=========================================  ====  =========================================
raised                                     exit  stderr (one line)
=========================================  ====  =========================================
:class:`~deepmp_edge.core.errors.InputError`  2  ``error: <message>``
a usage error (bad option value, unknown)     2  ``error: <message> (see '<cmd> --help')``
:class:`~deepmp_edge.core.errors.Refusal`     3  ``refused: <message>``
another :class:`DeepMPError`                  1  ``error: <message>``
anything else (a bug)                         1  ``error: internal error: <Type>: <message>``
stdout closed by its reader (``| head``)      1  nothing (click's own handling of EPIPE)
=========================================  ====  =========================================

The exit code is always ``exc.exit_code`` of the :mod:`deepmp_edge.core.errors` class, so a new
subclass needs no change here. The traceback is printed only under the global ``--debug``
option (or ``DEEPMP_EDGE_DEBUG=1``). Commands never catch exceptions to map them: they raise.
"""

from __future__ import annotations

import sys
import traceback
from typing import Any

import typer
from typer import _click
from typer.core import TyperGroup

from deepmp_edge.core.errors import EXIT_BAD_INPUT, EXIT_ERROR, EXIT_REFUSED, DeepMPError, Refusal

__all__ = ["MappedGroup", "one_line", "error_line", "exit_code"]


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space."""
    return " ".join(str(text).split())


def exit_code(exc: BaseException) -> int:
    """The exit code of an exception: ``exc.exit_code`` for deepmp-edge's own, 1 for a bug."""
    if isinstance(exc, DeepMPError):
        return int(exc.exit_code)
    return EXIT_ERROR


def error_line(exc: BaseException) -> str:
    """The single stderr line printed for ``exc`` (see the module table)."""
    msg = one_line(exc)
    if isinstance(exc, Refusal) and exit_code(exc) == EXIT_REFUSED:
        return f"refused: {msg}"
    if isinstance(exc, DeepMPError):
        return f"error: {msg}"
    return f"error: internal error: {type(exc).__name__}: {msg or '(no message)'} (run with --debug for the traceback)"


def _debug(ctx: _click.Context) -> bool:
    import os

    return bool(ctx.params.get("debug")) or os.environ.get("DEEPMP_EDGE_DEBUG", "") not in ("", "0")


class MappedGroup(TyperGroup):
    """The root command group: runs a subcommand and maps whatever it raises (module table)."""

    def invoke(self, ctx: _click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort):
            raise
        except BrokenPipeError:  # the reader of stdout stopped early (``| head``): click's main
            raise  # silences stdout and exits 1, with no "internal error" line
        except _click.exceptions.NoArgsIsHelpError:
            raise
        except _click.exceptions.UsageError as exc:
            cmd = exc.ctx.command_path if exc.ctx is not None else ctx.command_path
            typer.echo(f"error: {one_line(exc.format_message())} (see '{cmd} --help')", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except _click.exceptions.ClickException as exc:
            typer.echo(f"error: {one_line(exc.format_message())}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except Exception as exc:  # the one mapping of the CLI: every error ends here
            if _debug(ctx):
                traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
            typer.echo(error_line(exc), err=True)
            raise typer.Exit(exit_code(exc)) from None
