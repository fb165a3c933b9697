"""The one error model of deepmp-edge: every error the project raises on purpose has one root.

=====================  ====  ==============================================================
class                  exit  meaning
=====================  ====  ==============================================================
``DeepMPError``        1     root: anything raised on purpose by deepmp-edge
``InputError``         2     a file, array or argument is missing, corrupt or of the wrong
                             kind (the caller's mistake; nothing was attempted)
``Refusal``            3     the input was valid but no plan may be emitted: out of
                             distribution, the surface, IK, the safety stage, the task not
                             achieved, an untrusted or tampered model, a failed gate
=====================  ====  ==============================================================

Anything else (a ``ValueError`` from numpy, a ``KeyError``) is a bug: the CLI prints one line,
exits 1, and shows the traceback only under ``--debug``. The CLI maps these classes to exit codes
in one place (:mod:`deepmp_edge.cli.errors`).
"""

from __future__ import annotations

__all__ = ["DeepMPError", "InputError", "Refusal", "EXIT_OK", "EXIT_ERROR", "EXIT_BAD_INPUT", "EXIT_REFUSED"]

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2
EXIT_REFUSED = 3


class DeepMPError(Exception):
    """Root of every error deepmp-edge raises on purpose; ``str(e)`` is one line."""

    exit_code = EXIT_ERROR

    def __str__(self) -> str:
        return " ".join(super().__str__().split())


class InputError(DeepMPError, ValueError):
    """A file or argument handed to deepmp-edge is missing, corrupt or of the wrong kind (exit 2).

    It is also a ``ValueError`` so that numpy-style callers may catch it as one; the CLI never
    catches a bare ``ValueError`` as bad input.
    """

    exit_code = EXIT_BAD_INPUT


class Refusal(DeepMPError):
    """Valid input, but no plan may be emitted (exit 3); ``str(e)`` names the reason in one line."""

    exit_code = EXIT_REFUSED
