"""The plan file's schema: :func:`validate_plan_dict` and :class:`PlanFormatError`.

The layout is described in :mod:`deepmp_edge.safety.plan_io`. Both file forms validate here:
the JSON file (:mod:`~deepmp_edge.safety.plan_io`) and the rosbag2 folder
(:mod:`~deepmp_edge.safety.plan_bag`), so neither reader imports the other's module back.
"""

from __future__ import annotations

import math
from itertools import chain

import numpy as np

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.core.validate import InputError

__all__ = ["FORMAT", "FORMAT_VERSION", "FRAME_ID", "PlanFormatError", "validate_plan_dict", "validate_plan_parts",
           "point_arrays_valid"]

FORMAT, FORMAT_VERSION = "deepmp-edge/plan", 2
#: The frame the joint trajectory's header names (the Panda's base).
FRAME_ID = "panda_link0"


class PlanFormatError(InputError):
    """A plan file or dict does not follow the plan schema."""


def _finite_list(x, n: int, what: str) -> None:
    if not isinstance(x, list) or len(x) != n:
        raise PlanFormatError(f"{what}: expected a list of {n} numbers")
    for v in x:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
            raise PlanFormatError(f"{what}: expected finite numbers, got {v!r}"[:200])


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer beyond the float range (JSON allows any number of digits)
        return False


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_plan_dict(d: object) -> None:
    """Raise :class:`PlanFormatError` (one line) unless ``d`` follows the plan schema (module docstring)."""
    _validate_head(d)
    pts = d["trajectory"].get("points")
    if not isinstance(pts, list) or len(pts) < 2:
        raise PlanFormatError("trajectory.points: expected a list of at least 2 points")
    if not _points_ok(pts, len(JOINT_NAMES)):
        _point_error(pts, len(JOINT_NAMES))
    _validate_metadata(d, len(pts))


def validate_plan_parts(d: object, n_points: int) -> None:
    """Every check of :func:`validate_plan_dict` but those of the points themselves.

    For a reader that decoded and checked ``n_points`` trajectory points in bulk with the same
    rules (:func:`deepmp_edge.safety.plan_io.read_plan_arrays`); ``d`` is the document without
    them (``trajectory.points`` absent). Raises the error :func:`validate_plan_dict` raises
    first on the whole document when its points are valid.
    """
    _validate_head(d)
    if n_points < 2:
        raise PlanFormatError("trajectory.points: expected a list of at least 2 points")
    _validate_metadata(d, n_points)


def point_arrays_valid(ns: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> bool:
    """Whether the points ``plan_to_dict`` builds from these arrays pass every rule of
    :func:`validate_plan_dict` about points (then :func:`validate_plan_parts` checks the rest).

    Parameters
    ----------
    ns : (K,) int64, time from start, ns; q, qd, qdd : (K, 7) float64

    The rules in bulk: at least 2 points, 7 finite numbers in each list, times from 0 on
    (``sec >= 0``; ``nanosec`` is ``ns % 10**9``, in range) strictly increasing. False means the
    caller validates the dicts, which names the first problem.
    """
    n = len(JOINT_NAMES)
    if ns.ndim != 1 or len(ns) < 2 or any(a.shape != (len(ns), n) for a in (q, qd, qdd)):
        return False
    if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(qdd).all()):
        return False
    return bool(ns[0] >= 0 and (np.diff(ns) > 0).all())


def _validate_head(d: object) -> None:
    """Format, version, the trajectory's header and joint names (before the points)."""
    if not isinstance(d, dict):
        raise PlanFormatError("plan: expected a JSON object")
    if d.get("format") != FORMAT or d.get("format_version") != FORMAT_VERSION:
        if "points" in d and "trajectory" not in d:
            raise PlanFormatError("plan: the pre-ROS-2 layout (top-level points, secs/nsecs) is no longer read; "
                                  "plan again")
        raise PlanFormatError(f"plan: expected format {FORMAT!r} version {FORMAT_VERSION}, got "
                              f"{d.get('format')!r} version {d.get('format_version')!r}")
    for key in ("trajectory", "metadata"):
        if not isinstance(d.get(key), dict):
            raise PlanFormatError(f"plan: missing object {key!r}")
    traj = d["trajectory"]
    hdr = traj.get("header")
    if (not isinstance(hdr, dict) or hdr.get("frame_id") != FRAME_ID or not isinstance(hdr.get("stamp"), dict)
            or not all(_int(hdr["stamp"].get(k)) for k in ("sec", "nanosec"))):
        raise PlanFormatError(f"trajectory.header: expected {{stamp: {{sec, nanosec}}, frame_id: {FRAME_ID!r}}}")
    if traj.get("joint_names") != list(JOINT_NAMES):
        raise PlanFormatError(f"trajectory.joint_names: expected {list(JOINT_NAMES)}, got {traj.get('joint_names')!r}")


def _validate_metadata(d: dict, n_points: int) -> None:
    """The safety report, and an exam's segments against the number of points (after the points)."""
    meta = d["metadata"]
    rep = meta.get("safety_report")
    if not isinstance(rep, dict) or not all(k in rep for k in ("task", "passed", "checks", "config")):
        raise PlanFormatError("metadata.safety_report: expected an object with task, passed, checks and config")
    if rep["task"] not in ("rtp", "wpp", "transfer", "exam"):
        raise PlanFormatError(f"safety_report.task: expected 'rtp', 'wpp', 'transfer' or 'exam', got {rep['task']!r}")
    if rep["task"] == "exam":
        _validate_segments(meta.get("segments"), n_points)


def _validate_segments(segs: object, n_points: int) -> None:
    """An examination: consecutive segments sharing their junction samples, each with its report."""
    if not isinstance(segs, list) or not segs:
        raise PlanFormatError("segments: an exam plan needs a non-empty list of segments")
    expect = 0
    for k, seg in enumerate(segs):
        if not isinstance(seg, dict):
            raise PlanFormatError(f"segments[{k}]: expected an object")
        a, b = seg.get("start_index"), seg.get("end_index")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (a, b)) or a != expect or b <= a:
            raise PlanFormatError(f"segments[{k}]: expected start_index {expect} < end_index, got {a}, {b}")
        rep = seg.get("safety_report")
        if not isinstance(rep, dict) or rep.get("task") not in ("rtp", "wpp", "transfer") or "start_state" not in rep:
            raise PlanFormatError(f"segments[{k}].safety_report: expected an rtp, wpp or transfer report with start_state")
        expect = b
    if expect != n_points - 1:
        raise PlanFormatError(f"segments: cover points 0..{expect}, but the plan has {n_points} points")


def _point_error(pts: list, n: int) -> None:
    """Walk the points one by one and raise the first problem (the precise, one-line message)."""
    prev = -1
    for i, pt in enumerate(pts):
        if not isinstance(pt, dict):
            raise PlanFormatError(f"points[{i}]: expected an object")
        for key in ("positions", "velocities", "accelerations"):
            if key not in pt:
                raise PlanFormatError(f"points[{i}]: missing {key!r}")
            _finite_list(pt[key], n, f"points[{i}].{key}")
        if pt.get("effort", []) != []:
            raise PlanFormatError(f"points[{i}].effort: expected an empty list (position/velocity control)")
        tfs = pt.get("time_from_start")
        if not isinstance(tfs, dict) or not all(_int(tfs.get(k)) for k in ("sec", "nanosec")):
            raise PlanFormatError(f"points[{i}].time_from_start: expected {{sec: int, nanosec: int}}")
        if not 0 <= tfs["nanosec"] < 1_000_000_000 or tfs["sec"] < 0:
            raise PlanFormatError(f"points[{i}].time_from_start: out of range {tfs}")
        ns = tfs["sec"] * 1_000_000_000 + tfs["nanosec"]
        if ns <= prev:
            raise PlanFormatError(f"points[{i}].time_from_start: times must increase strictly")
        prev = ns
    # nothing found: the bulk check is only stricter about types (numpy scalars in a dict built in
    # Python); the points are valid


def _points_ok(pts: list, n: int) -> bool:
    """Whether every point is well formed, checked in bulk (a 66 s exam has 66,000 points: the
    point-by-point walk took 2.9 s of CPU to read one; this takes a tenth of it)."""
    keys = ("positions", "velocities", "accelerations")
    if not all(type(pt) is dict and all(k in pt for k in keys) for pt in pts):
        return False
    for key in keys:
        rows = [pt[key] for pt in pts]
        if not all(type(r) is list and len(r) == n for r in rows):
            return False
        flat = list(chain.from_iterable(rows))
        if not set(map(type, flat)) <= {int, float}:
            return False
        try:
            if not np.all(np.isfinite(np.array(flat, dtype=float))):
                return False
        except OverflowError:  # an integer beyond the float range: named by the walk
            return False
    if any(pt.get("effort", []) != [] for pt in pts):
        return False
    tfs = [pt.get("time_from_start") for pt in pts]
    if not all(type(t) is dict for t in tfs):
        return False
    sec, nsec = [t.get("sec") for t in tfs], [t.get("nanosec") for t in tfs]
    if not set(map(type, sec)) | set(map(type, nsec)) <= {int}:
        return False
    try:
        sec_a, nsec_a = np.array(sec, dtype=np.int64), np.array(nsec, dtype=np.int64)
    except OverflowError:
        return False
    if np.any(nsec_a < 0) or np.any(nsec_a >= 1_000_000_000) or np.any(sec_a < 0):
        return False
    return bool(np.all(np.diff(sec_a * 1_000_000_000 + nsec_a) > 0))
