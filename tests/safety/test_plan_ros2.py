"""Plan files are ROS 2 ``trajectory_msgs/msg/JointTrajectory`` messages (issue 14), checked with rosbags'
real typestores (Humble and Jazzy): the file's ``trajectory`` object builds the message field by
field with no adapter, survives a CDR round trip, and the metadata stays beside it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.safety import SafetyConfig, SafetyReport, read_plan, write_plan
from deepmp_edge.safety.plan_io import FRAME_ID, PlanFormatError, plan_arrays, plan_metadata

rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402


def small_plan(n=50):
    t = np.arange(n) * 1e-3
    q = np.linspace(0, 1, n)[:, None] * np.linspace(0.1, 0.7, 7)[None] + np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785])
    qd = np.gradient(q, 1e-3, axis=0)
    rep = SafetyReport("rtp", SafetyConfig().to_dict(), q[0].tolist())
    rep.passed = True
    rep.durations = {"retime": 12.5}
    return type("P", (), {"t": t, "q": q, "qd": qd, "qdd": np.gradient(qd, 1e-3, axis=0), "report": rep})()


def build(ts, cls_name: str, value):
    """A typestore message from a plain dict whose keys are exactly the message's field names."""
    cls = ts.types[cls_name]
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name == "__msgtype__":
            continue
        v = value[f.name]  # KeyError = the JSON does not follow the message
        sub = str(f.type)
        if isinstance(v, dict):
            kwargs[f.name] = build(ts, _nested(ts, cls, f.name), v)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            kwargs[f.name] = [build(ts, "trajectory_msgs/msg/JointTrajectoryPoint", x) for x in v]
        elif isinstance(v, list) and "ndarray" in sub:
            kwargs[f.name] = np.asarray(v, dtype=np.float64)
        else:
            kwargs[f.name] = v
    return cls(**kwargs)


def _nested(ts, cls, name):
    return {("header",): "std_msgs/msg/Header", ("stamp",): "builtin_interfaces/msg/Time",
            ("time_from_start",): "builtin_interfaces/msg/Duration"}[(name,)]


@pytest.mark.parametrize("store", [Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY])
def test_the_trajectory_is_a_joint_trajectory_message_that_round_trips(tmp_path, store):
    path = tmp_path / "plan.json"
    plan = small_plan()
    write_plan(path, plan, {"task": "rtp", "model": "test"})
    d = json.loads(path.read_text())
    assert set(d) == {"format", "format_version", "trajectory", "metadata"}  # no timings unless asked
    ts = get_typestore(store)
    msg = build(ts, "trajectory_msgs/msg/JointTrajectory", d["trajectory"])
    raw = ts.serialize_cdr(msg, "trajectory_msgs/msg/JointTrajectory")
    back = ts.deserialize_cdr(raw, "trajectory_msgs/msg/JointTrajectory")
    assert back.header.frame_id == FRAME_ID == "panda_link0" and list(back.joint_names) == list(JOINT_NAMES)
    assert len(back.points) == 50 and back.points[7].effort.size == 0
    np.testing.assert_array_equal(np.array([p.positions for p in back.points]), plan.q)
    np.testing.assert_array_equal(np.array([p.accelerations for p in back.points]), plan.qdd)
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in back.points])
    np.testing.assert_allclose(t, plan.t, atol=1e-12)
    meta = plan_metadata(read_plan(path))
    assert meta["model"] == "test" and meta["safety_report"]["passed"] and "durations_ms" not in meta["safety_report"]
    np.testing.assert_array_equal(plan_arrays(read_plan(path)).qd, plan.qd)


def test_timings_are_a_separate_optional_field_and_files_are_deterministic(tmp_path):
    plan = small_plan()
    write_plan(tmp_path / "a.json", plan, {"task": "rtp"})
    plan.report.durations = {"retime": 99.0}  # another run, other wall-clock times
    write_plan(tmp_path / "b.json", plan, {"task": "rtp"})
    write_plan(tmp_path / "c.json", plan, {"task": "rtp"}, timings=True)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert json.loads((tmp_path / "c.json").read_text())["timings"] == {"durations_ms": {"retime": 99.0}}
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644


def test_ros1_names_and_the_old_layout_are_refused_naming_the_field(tmp_path):
    write_plan(tmp_path / "p.json", small_plan(), {"task": "rtp"})
    d = json.loads((tmp_path / "p.json").read_text())
    d["trajectory"]["points"][3]["time_from_start"] = {"secs": 0, "nsecs": 3_000_000}
    (tmp_path / "ros1.json").write_text(json.dumps(d))
    with pytest.raises(PlanFormatError, match=r"points\[3\].time_from_start.*sec: int, nanosec: int"):
        read_plan(tmp_path / "ros1.json")
    old = {"joint_names": list(JOINT_NAMES), "points": [], "safety_report": {}}
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(PlanFormatError, match="pre-ROS-2 layout"):
        read_plan(tmp_path / "old.json")
    d = json.loads((tmp_path / "p.json").read_text())
    d["trajectory"]["header"]["frame_id"] = "world"
    (tmp_path / "frame.json").write_text(json.dumps(d))
    with pytest.raises(PlanFormatError, match="panda_link0"):
        read_plan(tmp_path / "frame.json")


def test_a_rosbag2_plan_holds_the_trajectory_and_metadata_topics_and_reads_back(tmp_path):
    from rosbags.rosbag2 import Reader

    from deepmp_edge.safety.plan_bag import METADATA_TOPIC, TRAJECTORY_TOPIC, write_plan_bag
    from deepmp_edge.safety.plan_io import plan_to_dict

    doc = plan_to_dict(small_plan(), {"task": "rtp", "model": "test"})
    bag = write_plan_bag(tmp_path / "bag", doc)
    ts = get_typestore(Stores.ROS2_JAZZY)  # written with Humble's definitions, read with Jazzy's
    with Reader(bag) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        msgs = {c.topic: ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()}
    assert topics == {TRAJECTORY_TOPIC: "trajectory_msgs/msg/JointTrajectory", METADATA_TOPIC: "std_msgs/msg/String"}
    assert json.loads(msgs[METADATA_TOPIC].data)["metadata"]["model"] == "test"
    np.testing.assert_array_equal(np.array([p.positions for p in msgs[TRAJECTORY_TOPIC].points]), small_plan().q)
    back = read_plan(bag)  # the same reader as for JSON files
    assert back["trajectory"] == doc["trajectory"] and back["metadata"] == doc["metadata"]
    assert not [p for p in tmp_path.iterdir() if p.name != "bag"]  # no temporary folder left
    with pytest.raises(Exception, match="exists"):
        write_plan_bag(tmp_path / "bag", doc)  # never replaced
    (bag / "metadata.yaml").write_text("not: [a bag")
    with pytest.raises(PlanFormatError, match="bag"):
        read_plan(bag)
