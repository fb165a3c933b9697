"""What every command module shares: the one-line failure :func:`fail` and argument parsers.

Command modules import this module, never :mod:`deepmp_edge.cli` itself (the package imports
them to register their commands): the dependency points one way. The exit codes are those of
:mod:`deepmp_edge.core.errors` (re-exported here and by :mod:`deepmp_edge.cli`).
"""

from __future__ import annotations

import math

import typer

from deepmp_edge.core.errors import EXIT_BAD_INPUT, EXIT_ERROR, EXIT_OK, EXIT_REFUSED, InputError

__all__ = ["fail", "parse_floats", "EXIT_OK", "EXIT_ERROR", "EXIT_BAD_INPUT", "EXIT_REFUSED"]


def fail(message: str, code: int = EXIT_BAD_INPUT) -> typer.Exit:
    """Print a one-line error to stderr and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def parse_floats(text: str, n: int, name: str) -> list[float]:
    """``'a,b,c'`` -> ``[a, b, c]``: exactly ``n`` finite numbers, else :class:`InputError` naming ``name``."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{name}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise InputError(f"{name}: expected {n} comma-separated numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{name}: expected finite numbers, got {text!r}")
    return vals
