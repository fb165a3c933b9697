"""Plan files as rosbag2 folders (``plan --format ros2-bag``), read back by ``verify-plan``.

A bag holds one message on each of two topics, both at time 0:

==========================  ===============================  =====================================
topic                       type                             content
==========================  ===============================  =====================================
:data:`TRAJECTORY_TOPIC`    trajectory_msgs/msg/JointTrajectory  the plan file's ``trajectory``
:data:`METADATA_TOPIC`      std_msgs/msg/String              JSON: format, metadata (and timings)
==========================  ===============================  =====================================

Written with rosbags (sqlite3 storage, bag version 8, readable by ROS 2 Humble and Jazzy) into a
temporary folder beside the target and renamed into place only when complete; the target must
not exist (a bag is never replaced). :func:`read_plan_bag` returns the same dict as
:func:`deepmp_edge.safety.plan_io.read_plan` reads from JSON, validated the same way.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from deepmp_edge.core.errors import InputError
from deepmp_edge.safety.plan_schema import PlanFormatError, validate_plan_dict

__all__ = ["TRAJECTORY_TOPIC", "METADATA_TOPIC", "write_plan_bag", "read_plan_bag", "is_plan_bag", "bag_bytes",
           "require_rosbags"]

TRAJECTORY_TOPIC = "/deepmp_edge/plan"
METADATA_TOPIC = "/deepmp_edge/plan_metadata"
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
STRING_TYPE = "std_msgs/msg/String"


def require_rosbags() -> None:
    """Raise :class:`InputError` (before any work) when rosbags is not installed."""
    _typestore()


def _typestore():
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("rosbag2 plans need the rosbags package (pip install rosbags)") from None
    return get_typestore(Stores.ROS2_HUMBLE)


def _message(ts, traj: dict):
    """The typestore JointTrajectory of a plan file's ``trajectory`` object (same field names)."""
    t = ts.types
    hdr = traj["header"]
    return t[TRAJECTORY_TYPE](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](**hdr["stamp"]),
                                        frame_id=hdr["frame_id"]),
        joint_names=list(traj["joint_names"]),
        points=[t["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.asarray(p["positions"], dtype=np.float64),
            velocities=np.asarray(p["velocities"], dtype=np.float64),
            accelerations=np.asarray(p["accelerations"], dtype=np.float64),
            effort=np.asarray(p["effort"], dtype=np.float64),
            time_from_start=t["builtin_interfaces/msg/Duration"](**p["time_from_start"]),
        ) for p in traj["points"]],
    )


def _trajectory(msg) -> dict:
    """A plan file's ``trajectory`` object from a deserialised JointTrajectory."""
    return {
        "header": {"stamp": {"sec": int(msg.header.stamp.sec), "nanosec": int(msg.header.stamp.nanosec)},
                   "frame_id": str(msg.header.frame_id)},
        "joint_names": [str(n) for n in msg.joint_names],
        "points": [{
            "positions": [float(x) for x in p.positions],
            "velocities": [float(x) for x in p.velocities],
            "accelerations": [float(x) for x in p.accelerations],
            "effort": [float(x) for x in p.effort],
            "time_from_start": {"sec": int(p.time_from_start.sec), "nanosec": int(p.time_from_start.nanosec)},
        } for p in msg.points],
    }


def write_plan_bag(path: str | Path, doc: dict) -> Path:
    """Write a validated plan document (``plan_to_dict`` / ``plans_document``) as a rosbag2 folder."""
    from rosbags.rosbag2 import Writer

    validate_plan_dict(doc)
    ts = _typestore()
    target = Path(path)
    if target.exists():
        raise InputError(f"{target}: exists; a rosbag2 plan is written into a new folder")
    side = {k: v for k, v in doc.items() if k != "trajectory"}
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        bag = tmp / target.name
        with Writer(bag, version=8) as writer:
            traj = writer.add_connection(TRAJECTORY_TOPIC, TRAJECTORY_TYPE, typestore=ts)
            meta = writer.add_connection(METADATA_TOPIC, STRING_TYPE, typestore=ts)
            writer.write(traj, 0, ts.serialize_cdr(_message(ts, doc["trajectory"]), TRAJECTORY_TYPE))
            text = json.dumps(side, allow_nan=False, separators=(",", ":"))
            writer.write(meta, 0, ts.serialize_cdr(ts.types[STRING_TYPE](data=text), STRING_TYPE))
        os.chmod(bag, 0o755)
        for f in bag.iterdir():
            os.chmod(f, 0o644)
        os.rename(bag, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def is_plan_bag(path: str | Path) -> bool:
    """A folder with a rosbag2 ``metadata.yaml``."""
    return Path(path).is_dir() and (Path(path) / "metadata.yaml").is_file()


def bag_bytes(path: str | Path) -> int:
    """Total size of a bag folder's files, bytes."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def read_plan_bag(path: str | Path) -> dict:
    """Read a rosbag2 plan back into the plan-file dict (validated); errors name the folder."""
    import struct

    from rosbags.rosbag2 import Reader, ReaderError

    p = Path(path)
    if not is_plan_bag(p):
        raise PlanFormatError(f"{p}: not a rosbag2 folder (no metadata.yaml)")
    ts = _typestore()
    found: dict[str, bytes] = {}
    try:
        with Reader(p) as reader:
            for conn, _, raw in reader.messages():
                if conn.topic in (TRAJECTORY_TOPIC, METADATA_TOPIC):
                    if conn.topic in found:
                        raise PlanFormatError(f"{p}: more than one message on {conn.topic}")
                    found[conn.topic] = bytes(raw)
    except ReaderError as exc:
        raise PlanFormatError(f"{p}: not a readable rosbag2 ({type(exc).__name__}: {' '.join(str(exc).split())})") \
            from None
    for topic in (TRAJECTORY_TOPIC, METADATA_TOPIC):
        if topic not in found:
            raise PlanFormatError(f"{p}: no message on {topic}")
    try:
        side = json.loads(ts.deserialize_cdr(found[METADATA_TOPIC], STRING_TYPE).data)
        traj = _trajectory(ts.deserialize_cdr(found[TRAJECTORY_TOPIC], TRAJECTORY_TYPE))
    except (ValueError, KeyError, IndexError, struct.error) as exc:  # truncated CDR, bad JSON
        raise PlanFormatError(f"{p}: malformed plan messages ({' '.join(str(exc).split())})") from None
    if not isinstance(side, dict):
        raise PlanFormatError(f"{p}: {METADATA_TOPIC}: expected a JSON object")
    doc = {**{k: v for k, v in side.items() if k != "trajectory"}, "trajectory": traj}
    try:
        validate_plan_dict(doc)
    except PlanFormatError as exc:
        raise PlanFormatError(f"{p}: {exc}") from None
    return doc
