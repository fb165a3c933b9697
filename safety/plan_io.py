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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.files import jsonable
from deepmp_edge.io.outputs import Staged

__all__ = [
    "write_plan", "read_plan", "validate_plan_dict", "plan_to_dict", "plan_json", "plan_arrays", "plan_metadata",
    "PlanArrays", "PlanFormatError",
]

RESERVED = ("safety_report",)
FORMAT, FORMAT_VERSION = "deepmp-edge/plan", 2
#: The frame the joint trajectory's header names (the Panda's base).
FRAME_ID = "panda_link0"


class PlanFormatError(InputError):
    """A plan file or dict does not follow the plan schema."""


def _untimed(report: dict) -> dict:
    """A report dict without its wall-clock durations (they differ run to run)."""
    return {k: v for k, v in report.items() if k != "durations_ms"}


def plan_to_dict(plan, extra: dict | None = None, timings: bool = False) -> dict:
    """The JSON-ready dict of a :class:`~deepmp_edge.safety.pipeline.SafePlan` plus ``extra`` keys.

    Deterministic for identical inputs: the stage durations (wall clock) are left out, or, with
    ``timings=True``, recorded apart under the optional top-level ``timings`` key.
    """
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(RESERVED))
    if clash:
        raise ValueError(f"extra: keys {clash} are reserved by the plan format")
    lengths = {len(plan.t), len(plan.q), len(plan.qd), len(plan.qdd)}
    if len(lengths) != 1:
        raise ValueError(f"plan: t, q, qd and qdd differ in length ({sorted(lengths)})")
    points = []
    for ti, qi, vi, ai in zip(plan.t, plan.q, plan.qd, plan.qdd):
        ns = int(round(float(ti) * 1e9))
        points.append({
            "positions": [float(x) for x in qi],
            "velocities": [float(x) for x in vi],
            "accelerations": [float(x) for x in ai],
            "effort": [],
            "time_from_start": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
        })
    report = plan.report.to_dict()
    meta = {"safety_report": _untimed(report)}
    meta.update(jsonable(extra))
    out = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "trajectory": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": FRAME_ID},
                       "joint_names": list(JOINT_NAMES), "points": points},
        "metadata": meta,
    }
    for seg in meta.get("segments", []) or []:
        if isinstance(seg, dict) and isinstance(seg.get("safety_report"), dict):
            seg["safety_report"] = _untimed(seg["safety_report"])
    if timings:
        out["timings"] = {"durations_ms": report.get("durations_ms", {})}
    return out


def plan_json(d: dict) -> bytes:
    """The bytes of a plan file: compact JSON, no NaN, key order as built (deterministic)."""
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def write_plan(path: str | Path, plan, extra: dict | None = None, timings: bool = False) -> None:
    """Write ``plan`` to ``path`` atomically (temporary file in the same folder + os.replace), 0644."""
    p = Path(path)
    d = plan_to_dict(plan, extra, timings)
    validate_plan_dict(d)
    p.parent.mkdir(parents=True, exist_ok=True)
    with Staged() as st:
        st.write_bytes(p, plan_json(d))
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


def read_plan(path: str | Path, max_bytes: int | None = None) -> dict:
    """Read and validate a plan file (JSON, or a rosbag2 folder); errors are one line naming it.

    ``max_bytes`` bounds the file size before anything is read (:class:`PlanFormatError`).
    """
    p = Path(path)
    if p.is_dir():  # a rosbag2 plan (plan --format ros2-bag)
        from deepmp_edge.safety.plan_bag import bag_bytes, read_plan_bag

        if max_bytes is not None and bag_bytes(p) > max_bytes:
            raise PlanFormatError(f"{p}: {bag_bytes(p) / 2**20:.1f} MiB is over the plan size bound")
        return read_plan_bag(p)
    if not p.is_file():
        raise PlanFormatError(f"plan file not found: {p}")
    size = p.stat().st_size
    if max_bytes is not None and size > max_bytes:
        raise PlanFormatError(f"{p}: {size / 2**20:.1f} MiB is over the {max_bytes / 2**20:.1f} MiB plan size bound")
    try:
        d = json.loads(p.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PlanFormatError(f"{p}: not valid JSON ({exc})") from None
    try:
        validate_plan_dict(d)
    except PlanFormatError as exc:
        raise PlanFormatError(f"{p}: {exc}") from None
    return d


def _finite_list(x, n: int, what: str) -> None:
    if not isinstance(x, list) or len(x) != n:
        raise PlanFormatError(f"{what}: expected a list of {n} numbers")
    for v in x:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise PlanFormatError(f"{what}: expected finite numbers, got {v!r}")


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_plan_dict(d: object) -> None:
    """Raise :class:`PlanFormatError` (one line) unless ``d`` follows the plan schema (module docstring)."""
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
    pts = traj.get("points")
    if not isinstance(pts, list) or len(pts) < 2:
        raise PlanFormatError("trajectory.points: expected a list of at least 2 points")
    n = len(JOINT_NAMES)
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
    meta = d["metadata"]
    rep = meta.get("safety_report")
    if not isinstance(rep, dict) or not all(k in rep for k in ("task", "passed", "checks", "config")):
        raise PlanFormatError("metadata.safety_report: expected an object with task, passed, checks and config")
    if rep["task"] not in ("rtp", "wpp", "transfer", "exam"):
        raise PlanFormatError(f"safety_report.task: expected 'rtp', 'wpp', 'transfer' or 'exam', got {rep['task']!r}")
    if rep["task"] == "exam":
        _validate_segments(meta.get("segments"), len(pts))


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
