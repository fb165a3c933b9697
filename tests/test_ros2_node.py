"""The documented ROS 2 node (docs/ros2_node.py): its callbacks work without ROS."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from deepmp_edge.core.robot import HOME
from deepmp_edge.sim.demonstrations import wpp_phantom
from deepmp_edge.sim.render import render_scene

NODE = Path(__file__).resolve().parents[1] / "docs" / "ros2_node.py"


@pytest.fixture(scope="module")
def node_module():
    spec = importlib.util.spec_from_file_location("ros2_node", NODE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # imports no ROS at module level
    return mod


def test_the_example_is_short_and_imports_no_ros_at_module_level():
    src = NODE.read_text()
    head = src[: src.index("def main(")]
    assert "rclpy" not in head.replace("needs rclpy", "") and len(src.splitlines()) < 100


def test_node_waits_for_inputs_then_refuses_in_one_line_or_plans_from_the_measured_state(node_module, monkeypatch):
    logic = node_module.ExamPlanner(threads=1)
    doc, why = logic.plan_exam_now()
    assert doc is None and "no camera frame" in why
    rgb, depth = render_scene(wpp_phantom("II"), np.random.default_rng(13))
    depth = depth.astype(np.float32)
    depth[:5] = np.nan  # REP 118 invalid pixels
    logic.on_frame(rgb, depth)
    names = [f"panda_joint{i}" for i in range(7, 0, -1)]  # /joint_states in another order
    logic.on_joint_state(names + ["panda_finger_joint1"], list(HOME[::-1]) + [0.04])
    np.testing.assert_allclose(logic.joints, HOME)
    # the planning itself is the exam's (tested elsewhere): here only the callback's contract
    from deepmp_edge.core.errors import Refusal

    seen = {}

    def fake_exam(planner, image, dep, start_state=None, workers=None):
        seen["start"], seen["nan"], seen["workers"] = start_state, bool(np.isnan(dep).any()), workers
        raise Refusal("exam incomplete: for the test")

    monkeypatch.setattr(node_module, "plan_exam", fake_exam)
    doc, why = logic.plan_exam_now()
    assert doc is None and why == "refused: exam incomplete: for the test" and "\n" not in why
    np.testing.assert_allclose(seen["start"], HOME)
    assert seen["nan"] is False  # NaN depth mapped to 0 (invalid) before planning
    assert seen["workers"] is logic.workers and logic.workers.workers == 2  # the node's warm worker processes


def test_node_publishes_a_ros2_trajectory_that_starts_at_the_measured_state(node_module, monkeypatch):
    from deepmp_edge.planning.exam import Exam

    logic = node_module.ExamPlanner(threads=1)
    rgb, depth = render_scene(wpp_phantom("II"), np.random.default_rng(13))
    logic.on_frame(rgb, depth)
    measured = HOME + np.array([0.02, -0.01, 0.0, 0.01, 0.0, 0.0, -0.02])
    logic.on_joint_state([f"panda_joint{i}" for i in range(1, 8)], list(measured))

    def reach_only(planner, image, dep, start_state=None, workers=None):  # one real segment keeps the test fast
        return Exam(segments=[planner.plan(image, dep, task="rtp", start_state=start_state)], expected_wedges=0)

    monkeypatch.setattr(node_module, "plan_exam", reach_only)
    doc, why = logic.plan_exam_now()
    assert why == "ok"
    traj = doc["trajectory"]
    assert traj["header"]["frame_id"] == "panda_link0" and traj["joint_names"][0] == "panda_joint1"
    first = traj["points"][0]
    np.testing.assert_allclose(first["positions"], measured, atol=1e-9)
    assert set(first["time_from_start"]) == {"sec", "nanosec"} and first["effort"] == []
