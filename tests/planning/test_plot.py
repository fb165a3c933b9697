"""Plan pictures: the series behind the panels, clipping to the image, and the PNG itself.

A minimum-jerk reach from HOME onto the synthetic dome (sim.dome) stands in for a planner
segment: it starts far above the skin and ends 2 mm inside it, so the slow zone, clearance and
indentation have known values at both ends.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.robot import HOME, forward_kinematics, load_panda
from deepmp_edge.planning.plot import plan_series, plot_plan, project_path
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.sim.dome import contact_pose

PRESS = 0.002


def _segment(q0: np.ndarray, q1: np.ndarray, duration: float = 2.0, task: str = "rtp", goal=None) -> SimpleNamespace:  # noqa: ANN001
    t = np.arange(0, int(duration * 1000) + 1) / 1000.0
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    dq = q1 - q0
    safe = SimpleNamespace(t=t, q=q0 + s[:, None] * dq, qd=sd[:, None] * dq, qdd=sdd[:, None] * dq,
                           report=SimpleNamespace(passed=True))
    return SimpleNamespace(task=task, model_id="test-model", safe=safe, duration=float(t[-1]), goal=goal)


@pytest.fixture(scope="module")
def reach() -> SimpleNamespace:
    q1 = contact_pose(press=PRESS)
    goal = SimpleNamespace(task="rtp", goal=forward_kinematics(q1)[0], start=None)
    return _segment(HOME, q1, goal=goal)


def test_series_normalise_by_the_limits_and_find_the_slow_zone(reach, scene):
    cfg = SafetyConfig.load()
    lim = load_panda().limits
    ser = plan_series([reach], scene, cfg)
    k = 700
    np.testing.assert_allclose(ser.q_norm[k], (reach.safe.q[k] - (lim.upper + lim.lower) / 2) / ((lim.upper - lim.lower) / 2))
    np.testing.assert_allclose(ser.qd_norm[k], reach.safe.qd[k] / lim.velocity)
    assert np.all(np.abs(ser.q_norm) <= 1)
    # the contact-point speed: zero at rest, positive on the way, equal to |dp| / dt
    assert ser.speed[0] < 1e-3 and ser.speed[-1] < 1e-3 and ser.speed.max() > 0.05
    p = forward_kinematics(reach.safe.q[k - 1 : k + 2])[0]
    assert ser.speed[k] == pytest.approx(np.linalg.norm(p[2] - p[0]) / 0.002, rel=1e-6)
    # far above the dome at HOME, 2 mm inside it at the end
    assert ser.clearance[0] > 0.1 and not ser.slow[0] and ser.cap[0] == cfg.free_speed
    assert ser.slow[-1] and ser.cap[-1] == cfg.approach_speed
    assert ser.clearance[-1] == 0.0 and ser.indentation[-1] == pytest.approx(PRESS, abs=1.5e-3)
    # the slow zone is where the contact point is within the approach distance
    assert np.array_equal(ser.slow, ser.clearance < cfg.approach_distance)
    assert 0 < ser.slow.sum() < len(ser.slow)


def test_segments_concatenate_in_time_and_without_a_scene_nothing_is_guessed(reach):
    back = _segment(reach.safe.q[-1], HOME, 1.0, task="transfer")
    ser = plan_series([reach, back])
    assert np.all(np.diff(ser.t) >= 0) and ser.t[-1] == pytest.approx(3.0)
    assert set(np.unique(ser.segment)) == {0, 1}
    assert np.isnan(ser.clearance).all() and not ser.slow.any()


def test_project_path_clips_to_the_image(reach):
    ext = camera_extrinsics()
    inside = reach.goal.goal
    cam_pos = ext[:3, 3]
    uv = project_path(np.array([inside, inside + [0.0, 1.0, 0.0], cam_pos + [0, 0, 0.2]]), D435I, ext)
    assert np.all(np.isfinite(uv[0])) and 0 <= uv[0, 0] < D435I.width and 0 <= uv[0, 1] < D435I.height
    assert np.isnan(uv[1]).all()  # 1 m to the side: outside the image
    assert np.isnan(uv[2]).all()  # behind the camera


def test_plot_writes_a_png_with_the_frame_and_the_panels(reach, scene, tmp_path):
    image = np.zeros((480, 640, 3), np.uint8)
    image[:] = (40, 160, 60)
    out = plot_plan(tmp_path / "p.png", image, [reach], scene=scene)
    png = cv2.imread(str(out))[:, :, ::-1]
    assert png.shape == (950, 1600, 3)
    green = np.all(np.abs(png.astype(int) - (40, 160, 60)) < 4, axis=-1)
    assert green.sum() > 0.15 * png.shape[0] * png.shape[1]  # the frame fills the left panel
    assert green[:, 1000:].sum() == 0  # and stays left of the time panels
    slow = np.all(np.abs(png.astype(int) - (253, 230, 200)) < 14, axis=-1)  # the shaded slow zone
    assert slow[:, 950:].sum() > 1000
    packed = (png[..., 0].astype(np.uint32) << 16) | (png[..., 1].astype(np.uint32) << 8) | png[..., 2]
    assert len(np.unique(packed)) > 200


def test_the_batched_contact_point_is_forward_kinematics(reach):
    from deepmp_edge.planning.plot import _contact_points

    rng = np.random.default_rng(3)
    lim = load_panda().limits
    q = np.concatenate([reach.safe.q, rng.uniform(lim.lower, lim.upper, (500, 7))])
    np.testing.assert_allclose(_contact_points(q), forward_kinematics(q)[0], rtol=0, atol=1e-12)
    assert _contact_points(q[:0]).shape == (0, 3)
