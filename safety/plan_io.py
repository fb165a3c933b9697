"""Plan files: a ROS 2 ``trajectory_msgs/msg/JointTrajectory`` in JSON, metadata beside it, atomic.

Layout (``format_version`` 2)::

    {
      "format": "deepmp-edge/plan", "format_version": 2,
      "trajectory": {                                  # trajectory_msgs/msg/JointTrajectory
        "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "panda_link0"},
        "joint_names": ["panda_joint1", ... "panda_joint7"],
        "points": [{"positions": [7], "velocities": [7], "accelerations": [7], "effort": [],
                    "time_from_start": {"sec": int, "nanosec": int}}, ...]   # 1 kHz
      },
      "metadata": {"safety_report": {...}, ... model, model_sha256, weights, segments, ...},
      "timings": {"durations_ms": {...}}              # optional (--timings): wall clock
    }

``trajectory`` loads as the message as it is (rosbags' typestores, ``rclpy``'s
``set_message_fields``); the header stamp is 0 ("start when received", as ROS controllers read
it). Everything but ``timings`` is a function of the inputs, so identical inputs give identical
files.

Writing (:func:`write_plan`, :func:`plan_bytes`) goes from the trajectory arrays to the bytes:
the points are checked on the arrays (``plan_schema.point_arrays_valid``, the dict rules in
bulk) and written by ``plan_encode.points_json``, never as 10^5 dicts; any plan those do not
take (a non-finite value, a time out of order, ...) goes through :func:`plan_to_dict`,
:func:`validate_plan_dict` and :func:`plan_json`, the reference path, with its errors. Both give
``json.dumps(plan_to_dict(...), allow_nan=False, separators=(",", ":"))`` byte for byte
(tests/safety/test_plan_bytes.py).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.io.files import jsonable
from deepmp_edge.io.outputs import Staged
from deepmp_edge.safety.plan_bag import bag_bytes, read_plan_bag
from deepmp_edge.safety.plan_encode import document_json, plan_json_bytes, points_json
from deepmp_edge.safety.plan_fast import decode_points_fast, gc_paused
from deepmp_edge.safety.plan_schema import (
    FORMAT,
    FORMAT_VERSION,
    FRAME_ID,
    PlanFormatError,
    point_arrays_valid,
    validate_plan_dict,
    validate_plan_parts,
)

__all__ = [
    "write_plan", "read_plan", "read_plan_arrays", "validate_plan_dict", "plan_to_dict", "plan_json", "plan_arrays",
    "plan_metadata", "PlanArrays", "PlanFormatError", "plan_document", "plan_bytes", "point_arrays",
]

RESERVED = ("safety_report",)


def _untimed(report: dict) -> dict:
    """A report dict without its wall-clock durations (they differ run to run)."""
    return {k: v for k, v in report.items() if k != "durations_ms"}


def _rows(a) -> list:
    """The rows of a (K, n) array as lists of Python floats: ``[[float(x) for x in row] for row
    in a]``, the same numbers (float32 or float64 alike), by one ``tolist``."""
    return np.asarray(a).astype(np.float64, copy=False).tolist()


def _checked(plan, extra: dict | None) -> dict:
    """``extra`` as a new dict, after the checks :func:`plan_to_dict` makes first."""
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(RESERVED))
    if clash:
        raise ValueError(f"extra: keys {clash} are reserved by the plan format")
    lengths = {len(plan.t), len(plan.q), len(plan.qd), len(plan.qdd)}
    if len(lengths) != 1:
        raise ValueError(f"plan: t, q, qd and qdd differ in length ({sorted(lengths)})")
    return extra


_FLOATS = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


def point_arrays(plan) -> tuple | None:
    """The trajectory as the plan file writes it: ``(ns, q, qd, qdd)``, or None.

    ns (K,) int64 is ``int(round(float(t) * 1e9))`` of each time (numpy's rint rounds half to
    even, as ``round`` does); q, qd, qdd (K, n) float64 are the arrays' values. None where a time
    is not finite or not below 2**62 ns in magnitude, or an array is not a float array of the
    expected rank (:func:`plan_to_dict` then converts point by point, with its errors).
    """
    try:
        t = np.asarray(plan.t)
        arrays = [np.asarray(a) for a in (plan.q, plan.qd, plan.qdd)]
    except (TypeError, ValueError):  # ragged or odd sequences: the reference conversion says what
        return None
    if t.ndim != 1 or t.dtype not in _FLOATS or any(a.ndim != 2 or a.dtype not in _FLOATS for a in arrays):
        return None
    x = t.astype(np.float64) * 1e9
    if not (np.abs(x) < 2.0**62).all():  # NaN fails too
        return None
    return (np.rint(x).astype(np.int64), *(a.astype(np.float64, copy=False) for a in arrays))


def _points(plan, arrays: tuple | None) -> list:
    """The point dicts (positions, velocities, accelerations, effort, time_from_start)."""
    if arrays is None:  # the reference conversion, a point at a time (and its errors)
        points = []  # rows as Python floats by tolist (the values float() gives, a row at a time)
        for ti, qi, vi, ai in zip(plan.t, _rows(plan.q), _rows(plan.qd), _rows(plan.qdd)):
            ns = int(round(float(ti) * 1e9))
            points.append({
                "positions": qi,
                "velocities": vi,
                "accelerations": ai,
                "effort": [],
                "time_from_start": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
            })
        return points
    ns, q, qd, qdd = arrays  # the same values in bulk; numpy's // and % floor as Python's do
    sec, nsec = (ns // 1_000_000_000).tolist(), (ns % 1_000_000_000).tolist()
    with gc_paused():  # ~10^5 new containers: the collector's passes over them only cost time
        return [{"positions": a, "velocities": v, "accelerations": c, "effort": [],
                 "time_from_start": {"sec": s, "nanosec": n}}
                for a, v, c, s, n in zip(q.tolist(), qd.tolist(), qdd.tolist(), sec, nsec)]


def _head(plan, extra: dict, timings: bool) -> dict:
    """The plan document without ``trajectory.points``."""
    report = plan.report.to_dict()
    meta = {"safety_report": _untimed(report)}
    meta.update(jsonable(extra))
    out = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "trajectory": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": FRAME_ID},
                       "joint_names": list(JOINT_NAMES)},
        "metadata": meta,
    }
    for seg in meta.get("segments", []) or []:
        if isinstance(seg, dict) and isinstance(seg.get("safety_report"), dict):
            seg["safety_report"] = _untimed(seg["safety_report"])
    if timings:
        out["timings"] = {"durations_ms": report.get("durations_ms", {})}
    return out


def _to_dict(plan, extra: dict | None, timings: bool) -> tuple[dict, tuple | None]:
    extra = _checked(plan, extra)
    arrays = point_arrays(plan)
    points = _points(plan, arrays)
    out = _head(plan, extra, timings)
    out["trajectory"]["points"] = points
    return out, arrays


def plan_to_dict(plan, extra: dict | None = None, timings: bool = False) -> dict:
    """The JSON-ready dict of a :class:`~deepmp_edge.safety.pipeline.SafePlan` plus ``extra`` keys.

    Deterministic for identical inputs: the stage durations (wall clock) are left out, or, with
    ``timings=True``, recorded apart under the optional top-level ``timings`` key.
    """
    return _to_dict(plan, extra, timings)[0]


def plan_document(plan, extra: dict | None = None, timings: bool = False) -> dict:
    """:func:`plan_to_dict` after :func:`validate_plan_dict` 's checks, with its errors.

    The points are checked on the arrays they were built from (``point_arrays_valid``, the same
    rules in bulk); where those fail, the dicts are validated and the error names the point.
    """
    d, arrays = _to_dict(plan, extra, timings)
    if arrays is not None and point_arrays_valid(*arrays):
        validate_plan_parts(d, len(arrays[0]))
    else:
        validate_plan_dict(d)
    return d


def plan_bytes(plan, extra: dict | None = None, timings: bool = False) -> bytes:
    """``plan_json(plan_document(plan, extra, timings))``, the same bytes or the same error,
    written straight from the arrays (:func:`~deepmp_edge.safety.plan_encode.points_json`)
    without the point dicts where the points are valid and plain."""
    checked = _checked(plan, extra)
    arrays = point_arrays(plan)
    if arrays is not None and point_arrays_valid(*arrays):
        doc = _head(plan, checked, timings)
        validate_plan_parts(doc, len(arrays[0]))
        points = points_json(*arrays)
        data = None if points is None else document_json(doc, points)
        if data is not None:
            return data
    return plan_json(plan_document(plan, extra, timings))


def plan_json(d: dict) -> bytes:
    """The bytes of a plan file: compact JSON, no NaN, key order as built (deterministic):
    ``json.dumps(d, allow_nan=False, separators=(",", ":"))``, its points encoded in bulk
    (:func:`~deepmp_edge.safety.plan_encode.plan_json_bytes`, the same bytes)."""
    return plan_json_bytes(d)


def write_plan(path: str | Path, plan, extra: dict | None = None, timings: bool = False) -> None:
    """Write ``plan`` to ``path`` atomically (temporary file in the same folder + os.replace), 0644."""
    p = Path(path)
    data = plan_bytes(plan, extra, timings)
    p.parent.mkdir(parents=True, exist_ok=True)
    with Staged() as st:
        st.write_bytes(p, data)
        st.commit()


@dataclass(frozen=True)
class PlanArrays:
    """The trajectory of a plan file: t (K,) s, q, qd, qdd (K, 7) rad, rad/s, rad/s^2."""

    t: object
    q: object
    qd: object
    qdd: object


def plan_arrays(d: dict) -> PlanArrays:
    """Arrays of a validated plan dict (see :func:`validate_plan_dict`)."""
    pts = d["trajectory"]["points"]
    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"] for p in pts])
    return PlanArrays(
        t,
        np.array([p["positions"] for p in pts], dtype=float),
        np.array([p["velocities"] for p in pts], dtype=float),
        np.array([p["accelerations"] for p in pts], dtype=float),
    )


def plan_metadata(d: dict) -> dict:
    """What a validated plan dict records beside its trajectory (report, model, segments, ...)."""
    return d["metadata"]


def _plan_bytes(p: Path, max_bytes: int | None) -> bytes:
    """The bytes of a plan file, after the checks that come before reading it."""
    if not p.is_file():
        raise PlanFormatError(f"plan file not found: {p}")
    size = p.stat().st_size
    if max_bytes is not None and size > max_bytes:
        raise PlanFormatError(f"{p}: {size / 2**20:.1f} MiB is over the {max_bytes / 2**20:.1f} MiB plan size bound")
    return p.read_bytes()


def _decode(p: Path, data: bytes) -> dict:
    """json.loads and :func:`validate_plan_dict`, errors naming the file (the reference reader)."""
    try:
        with gc_paused():
            d = json.loads(data)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer over Python's digit limit
        raise PlanFormatError(f"{p}: not valid JSON ({' '.join(str(exc).split())[:200]})") from None
    try:
        validate_plan_dict(d)
    except PlanFormatError as exc:
        raise PlanFormatError(f"{p}: {exc}") from None
    return d


def read_plan(path: str | Path, max_bytes: int | None = None) -> dict:
    """Read and validate a plan file (JSON, or a rosbag2 folder); errors are one line naming it.

    ``max_bytes`` bounds the file size before anything is read (:class:`PlanFormatError`).
    """
    p = Path(path)
    if p.is_dir():  # a rosbag2 plan (plan --format ros2-bag)
        if max_bytes is not None and bag_bytes(p) > max_bytes:
            raise PlanFormatError(f"{p}: {bag_bytes(p) / 2**20:.1f} MiB is over the plan size bound")
        return read_plan_bag(p)
    return _decode(p, _plan_bytes(p, max_bytes))


def read_plan_arrays(path: str | Path, max_bytes: int | None = None) -> tuple[dict, PlanArrays]:
    """Read and validate a plan file as :func:`read_plan` does, its points as arrays.

    Returns
    -------
    doc : dict, the validated plan document without ``trajectory.points`` (format, header,
        joint names, metadata, timings): :func:`plan_metadata` reads it
    arrays : :class:`PlanArrays` of the points, equal to ``plan_arrays(read_plan(path))``

    The same files are accepted and refused, with the same messages, as by :func:`read_plan`:
    the points are decoded in bulk and checked for the same rules (:mod:`.plan_fast`, about a
    third of ``json.loads``' time on a 66 s exam), and any file the bulk decoder does not take
    whole (not ASCII, NaN literals, a malformed point, ...) goes through :func:`read_plan`'s
    own path, which names the problem.
    """
    p = Path(path)
    if p.is_dir():
        d = read_plan(p, max_bytes)
        return _without_points(d), plan_arrays(d)
    data = _plan_bytes(p, max_bytes)
    fast = decode_points_fast(data)
    if fast is None:
        d = _decode(p, data)
        return _without_points(d), plan_arrays(d)
    doc, (t, q, qd, qdd) = fast
    try:
        validate_plan_parts(doc, len(t))
    except PlanFormatError as exc:
        raise PlanFormatError(f"{p}: {exc}") from None
    return doc, PlanArrays(t, q, qd, qdd)


def _without_points(d: dict) -> dict:
    return {**d, "trajectory": {k: v for k, v in d["trajectory"].items() if k != "points"}}
