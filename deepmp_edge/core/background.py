"""One call run beside the caller's own work, on a thread of its own (issue 12: the robot PC has
two cores; numpy's large-array loops, LAPACK and OpenCV release the GIL, so a frame's independent
steps overlap). No pool: a thread per call, joined before the call that started it returns.
"""

from __future__ import annotations

import threading

__all__ = ["Background"]


class Background:
    """``fn(*args)`` on a thread of its own, started at once; :meth:`result` waits for it and
    returns its value (or raises what it raised), :meth:`wait` only waits. A caller waits before
    it returns (in a ``finally``), so no such thread outlives the call that started it: none runs
    at a fork (the exam's worker processes) or at exit."""

    def __init__(self, fn, *args) -> None:
        self._out, self._exc = None, None
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="deepmp-edge-background")
        self._thread.start()

    def _run(self, fn, args) -> None:
        try:
            self._out = fn(*args)
        except BaseException as exc:  # handed to the caller by result()
            self._exc = exc

    def wait(self) -> None:
        self._thread.join()

    def result(self):
        self._thread.join()
        if self._exc is not None:
            raise self._exc
        return self._out
