"""Bulk decoding of a plan file's points: the JSON file straight to arrays, checked in bulk.

A 66 s exam is 66,000 points of 21 numbers; ``json.loads`` makes a Python object of each
(1.1 s of CPU on this machine, and 0.6 s more to check and convert them). Here msgspec decodes
the points against a typed schema (the types are checked while decoding: numbers, not
booleans or strings; exactly 7 of each; integer ``sec`` and ``nanosec``) and numpy checks the
rest (finite, ``nanosec`` in range, times strictly increasing, ``effort`` empty): 0.5 s in all.
Everything else in the file (header, metadata: a few hundred kB) is decoded by ``json`` itself.

:func:`decode_points_fast` takes a file whole or not at all: it returns ``None`` for anything it
does not accept (not ASCII, a NaN or Infinity literal, a malformed or non-finite point, msgspec
not installed, ...) and the caller then reads the file with ``json`` and
:func:`~deepmp_edge.safety.plan_schema.validate_plan_dict`, which name the problem. What it
accepts it decodes to the same numbers as ``json.loads`` (msgspec's float parser is correctly
rounded, as Python's is; tests/safety/test_plan_fast.py compares the two on plan files and on
edge cases), so both readers accept and refuse the same files.
"""

from __future__ import annotations

import gc
import json
from contextlib import contextmanager

import numpy as np

try:  # a dependency of the package; without it plan files are read with json alone (slower)
    import msgspec
except ImportError:  # pragma: no cover - exercised by monkeypatching in the tests
    msgspec = None

__all__ = ["decode_points_fast", "gc_paused", "available"]


@contextmanager
def gc_paused():
    """Pause the cyclic garbage collector (a plan holds ~10^5 small containers: its passes over
    them while they are being made only cost time; nothing decoded here is cyclic)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


_F7 = tuple[float, float, float, float, float, float, float]

if msgspec is not None:

    class _Duration(msgspec.Struct, gc=False):
        """builtin_interfaces/msg/Duration."""

        sec: int
        nanosec: int

    class _Point(msgspec.Struct, gc=False):
        """trajectory_msgs/msg/JointTrajectoryPoint as a plan file has it (7 joints, no effort)."""

        positions: _F7
        velocities: _F7
        accelerations: _F7
        time_from_start: _Duration
        effort: list = []

    #: the top-level and trajectory objects with raw members; the points against their schema
    _OBJECT = msgspec.json.Decoder(dict[str, msgspec.Raw])
    _POINTS = msgspec.json.Decoder(list[_Point])


def available() -> bool:
    """Whether the bulk decoder can run (msgspec is installed)."""
    return msgspec is not None


def decode_points_fast(data: bytes):
    """``(doc, (t, q, qd, qdd))`` of a plan file's bytes, or ``None`` where it does not take the file.

    ``doc`` is the document without ``trajectory.points`` (decoded by ``json``); t (K,) s and
    q, qd, qdd (K, 7) as :func:`~deepmp_edge.safety.plan_io.plan_arrays` computes them. The
    points satisfy every rule of :func:`~deepmp_edge.safety.plan_schema.validate_plan_dict`
    about points; the caller checks the rest (``validate_plan_parts``).
    """
    if msgspec is None or not data.isascii():  # what plan_json writes; other text goes through json
        return None
    top, points = _OBJECT, _POINTS
    try:
        with gc_paused():
            parts = top.decode(data)
            traj_raw = parts.get("trajectory")
            if traj_raw is None:
                return None
            traj = top.decode(traj_raw)
            if "points" not in traj:
                return None
            pts = points.decode(traj["points"])
            doc = {k: json.loads(bytes(v)) for k, v in parts.items() if k != "trajectory"}
            doc_traj = {k: json.loads(bytes(v)) for k, v in traj.items() if k != "points"}
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError):
        return None
    # the document's keys in the file's order, the trajectory where the file has it
    doc = {k: (doc_traj if k == "trajectory" else doc[k]) for k in parts}
    if len(pts) < 2 or any(p.effort for p in pts):
        return None
    try:
        q = np.array([p.positions for p in pts], dtype=float)
        qd = np.array([p.velocities for p in pts], dtype=float)
        qdd = np.array([p.accelerations for p in pts], dtype=float)
        sec = np.array([p.time_from_start.sec for p in pts], dtype=np.int64)
        nsec = np.array([p.time_from_start.nanosec for p in pts], dtype=np.int64)
    except OverflowError:  # an integer beyond int64
        return None
    if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()):
        return None
    if np.any(nsec < 0) or np.any(nsec >= 1_000_000_000) or np.any(sec < 0):
        return None
    if sec.max() >= 2**63 // 1_000_000_000 - 1 or not np.all(np.diff(sec * 1_000_000_000 + nsec) > 0):
        return None
    t = sec.astype(float) + 1e-9 * nsec.astype(float)
    return doc, (t, q, qd, qdd)
