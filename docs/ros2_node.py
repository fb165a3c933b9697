"""A ROS 2 node that keeps one warm deepmp-edge Planner (example; needs rclpy, cv_bridge, message_filters).

It listens to the wrist camera (colour + aligned depth, REP 118) and the robot's /joint_states,
and on a std_srvs/Trigger call plans the examination from the latest frame, starting at the
robot's MEASURED state. It publishes the plan as trajectory_msgs/JointTrajectory, or logs the
one-line refusal and publishes nothing. `on_frame` and `plan_exam_now` hold all the logic and
import no ROS, so tests call them directly (tests/test_ros2_node.py).
"""

from __future__ import annotations

import deepmp_edge  # noqa: F401  (first: it sets numpy's BLAS to one thread before numpy loads)
import numpy as np

from deepmp_edge import Planner, Refusal
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.exam_workers import ExamWorkers
from deepmp_edge.planning.plan_file import plans_document


class ExamPlanner:
    """The node's logic: one warm Planner, the latest frame, the robot's state, plan on request.

    ``workers`` processes plan the exam's wedge paths side by side (started at the first exam,
    warm after it; 0: all in the node's process)."""

    def __init__(self, model: str = "cnn_residual", threads: int = 1, workers: int = 2):
        self.planner = Planner(model=model, threads=threads)  # zoo loaded and signature-checked once
        self.workers = ExamWorkers(self.planner, workers) if workers else None
        self.frame: tuple[np.ndarray, np.ndarray] | None = None
        self.joints: np.ndarray | None = None

    def on_frame(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        """rgb: (480, 640, 3) uint8 RGB (cv_bridge 'rgb8'); depth: float metres, NaN invalid."""
        self.frame = (rgb, np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0))

    def on_joint_state(self, names: list[str], positions: list[float]) -> None:
        order = [f"panda_joint{i}" for i in range(1, 8)]
        self.joints = np.array([positions[names.index(n)] for n in order])

    def plan_exam_now(self) -> tuple[dict | None, str]:
        """The plan document (its 'trajectory' is a ROS 2 JointTrajectory), or None and why."""
        if self.frame is None or self.joints is None:
            return None, "no camera frame or joint state received yet"
        try:
            exam = plan_exam(self.planner, *self.frame, start_state=self.joints, workers=self.workers)
        except Refusal as exc:
            return None, f"refused: {exc}"
        return plans_document(exam.segments, exam.skipped, exam=exam.summary()), "ok"


def main() -> None:  # pragma: no cover - needs a ROS 2 installation
    import rclpy
    from cv_bridge import CvBridge
    from message_filters import ApproximateTimeSynchronizer, Subscriber
    from rclpy.node import Node
    from rosbags.typesys import get_typestore  # noqa: F401  (the same message layout as plan files)
    from sensor_msgs.msg import Image, JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    class DeepMPNode(Node):
        def __init__(self) -> None:
            super().__init__("deepmp_edge")
            self.logic, self.bridge = ExamPlanner(), CvBridge()
            self.pub = self.create_publisher(JointTrajectory, "deepmp_edge/plan", 1)
            self.create_subscription(JointState, "/joint_states", lambda m: self.logic.on_joint_state(m.name, m.position), 10)
            sync = ApproximateTimeSynchronizer([Subscriber(self, Image, "/camera/color/image_raw"),
                                                Subscriber(self, Image, "/camera/aligned_depth_to_color/image_raw")], 5, 0.05)
            sync.registerCallback(lambda c, d: self.logic.on_frame(self.bridge.imgmsg_to_cv2(c, "rgb8"),
                                                                   self.bridge.imgmsg_to_cv2(d) / (1000.0 if d.encoding == "16UC1" else 1.0)))
            self.create_service(Trigger, "deepmp_edge/plan_exam", self.on_trigger)

        def on_trigger(self, _req, res):
            doc, why = self.logic.plan_exam_now()
            if doc is not None:
                traj = doc["trajectory"]
                msg = JointTrajectory(joint_names=traj["joint_names"])
                msg.header.frame_id = traj["header"]["frame_id"]
                for p in traj["points"]:
                    pt = JointTrajectoryPoint(positions=p["positions"], velocities=p["velocities"], accelerations=p["accelerations"])
                    pt.time_from_start.sec, pt.time_from_start.nanosec = p["time_from_start"]["sec"], p["time_from_start"]["nanosec"]
                    msg.points.append(pt)
                self.pub.publish(msg)
            else:
                self.get_logger().warning(why)
            res.success, res.message = doc is not None, why
            return res

    rclpy.init()
    rclpy.spin(DeepMPNode())


if __name__ == "__main__":  # pragma: no cover
    main()
