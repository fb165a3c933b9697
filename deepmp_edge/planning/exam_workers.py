"""Worker processes that plan an examination's independent pieces side by side.

An exam's wedge paths all start from the nipple posture the reach ended in, so their first
attempts do not depend on one another, and neither do the transfers back to the nipple once the
wedges' ends are known (:func:`deepmp_edge.planning.exam.plan_exam`). :class:`ExamWorkers` runs
such pieces on ``workers`` processes, each holding its own :class:`Planner` built from the
caller's (the same model, zoo, configs; its manifest must hash to the caller's, so a zoo changed
on disk after the caller loaded it is refused, not silently used). The results are the ones the
caller's own process would compute: the pieces are deterministic, and
``tests/planning/test_exam_workers.py`` checks that an exam planned with workers equals the
serial one value for value.

The processes are started with ``spawn`` (onnxruntime and OpenMP thread pools do not survive a
fork) when the first exam is planned, each loads its models once, and they stay warm until
:meth:`ExamWorkers.close` (or the end of a ``with`` block). The first exam therefore pays the
workers' start (about as long as a cold ``deepmp-edge plan``); a robot session keeps one
:class:`ExamWorkers` for all its exams.
"""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Callable, Sequence

from deepmp_edge.core.errors import DeepMPError, InputError
from deepmp_edge.io.zoo import ZooError
from deepmp_edge.planning.planner import Planner

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

__all__ = ["ExamWorkers", "planner_spec", "serial_map"]

#: The worker process's planner, or why it could not be made (set once by the worker's
#: initializer; never in the caller's process).
_PLANNER: Planner | None = None
_START_ERROR: str | None = None


def planner_spec(planner: Planner) -> dict:
    """What rebuilds ``planner`` in another process, and its manifest's hash."""
    return {"model": planner.model, "zoo_dir": str(planner.zoo_dir), "safety_config": planner.safety_config,
            "config": planner.config, "intrinsics": planner.intrinsics_override,
            "manifest_sha256": _manifest_hash(planner.manifest)}


def _manifest_hash(manifest: dict) -> str:
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def _start(spec: dict) -> None:
    global _PLANNER, _START_ERROR
    try:
        p = Planner(model=spec["model"], zoo_dir=spec["zoo_dir"], threads=1, safety_config=spec["safety_config"],
                    intrinsics=spec["intrinsics"], config=spec["config"])
    except DeepMPError as exc:  # the zoo is unreadable or untrusted there: every call says so
        _START_ERROR = str(exc)
        return
    if _manifest_hash(p.manifest) != spec["manifest_sha256"]:
        _START_ERROR = f"{spec['zoo_dir']}: the zoo manifest changed after the planner loaded it"
        return
    _PLANNER = p


def _call(fn: Callable, args: tuple):
    if _PLANNER is None:
        raise ZooError(f"exam worker: {_START_ERROR}")
    return fn(_PLANNER, *args)


def serial_map(planner: Planner, fn: Callable, items: Sequence[tuple]) -> list:
    """``[fn(planner, *args) for args in items]``: the pieces in the caller's process."""
    return [fn(planner, *args) for args in items]


class ExamWorkers:
    """A pool of ``workers`` processes planning pieces of exams for ``planner``'s model and configs.

    Parameters
    ----------
    planner : Planner
        Its model, zoo folder and configs are what every worker uses.
    workers : int
        Processes (>= 1); one per core the robot PC can give the planner.
    """

    def __init__(self, planner: Planner, workers: int = 2):
        if int(workers) < 1:
            raise InputError(f"workers: expected at least 1, got {workers}")
        self.planner = planner
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None

    def map(self, planner: Planner, fn: Callable, items: Sequence[tuple]) -> list:
        """``fn(planner, *args)`` for every ``args`` in ``items``, on the workers, in order.

        ``fn`` must be a module-level function whose arguments and result pickle; ``planner``
        must be the planner the workers were made for."""
        if planner is not self.planner:
            raise InputError("exam workers: made for another planner")
        if not items:
            return []
        if self._pool is None:  # the pool's modules load here: ``plan`` (one exam, no workers) never needs them
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_start, initargs=(planner_spec(planner),))
        return list(self._pool.map(_call, [fn] * len(items), items))

    def close(self) -> None:
        """Stop the worker processes (a later :meth:`map` starts new ones)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "ExamWorkers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
