"""The camera pose corrected against the table (:func:`safety.scene.level_camera`), checked on frames
rendered from a known wrong pose (the simulator's true extrinsics are the reference)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.planning.perception import DetectionError, detect_nipple
from deepmp_edge.planning.planner import Planner, perceive
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.values import Frame
from deepmp_edge.safety.scene import level_camera, scene_from_depth
from deepmp_edge.sim.domain import perturb_extrinsics
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene

PH = Phantom(0.47, -0.07, 0.5)


def _frame(rot: np.ndarray, trans: np.ndarray, seed: int = 2):
    true = perturb_extrinsics(camera_extrinsics(), np.asarray(rot, float), np.asarray(trans, float))
    rgb, depth = render_scene(PH, np.random.default_rng(seed), extrinsics=true)
    return rgb, depth, true


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))


def test_a_tilted_camera_is_levelled_and_the_nipple_lands_where_it_is():
    """0.6 deg of tilt about a horizontal axis and 2 mm of height: the levelled pose is within
    0.05 deg of the true tilt, and the nipple's error drops from the tilt's ~6 mm to ~1 mm."""
    rgb, depth, true = _frame(np.radians([0.45, -0.4, 0.0]), [0.0, 0.0, 0.002])
    cam = level_camera(depth, D435I, camera_extrinsics())
    assert abs(np.degrees(cam.tilt) - np.degrees(_angle(true, camera_extrinsics()))) < 0.05
    assert _angle(cam.extrinsics, true) < np.radians(0.05)
    assert abs(cam.extrinsics[2, 3] - true[2, 3]) < 0.001
    before = detect_nipple(rgb, depth, D435I, camera_extrinsics()).position
    after = detect_nipple(rgb, depth, D435I, cam.extrinsics).position
    assert np.linalg.norm(before - PH.nipple) > 4e-3
    assert np.linalg.norm(after - PH.nipple) < 1.5e-3


def test_a_level_camera_is_left_alone_and_the_checker_rebuilds_the_planners_scene():
    rgb, depth, true = _frame([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    cam = level_camera(depth, D435I, camera_extrinsics())
    assert np.degrees(cam.tilt) < 0.02 and abs(cam.offset) < 3e-4
    frame = Frame(rgb, depth, D435I, camera_extrinsics())
    planned = perceive(frame, PlanningConfig()).scene  # the planner levels first, then builds
    rebuilt = scene_from_depth(depth, D435I, camera_extrinsics())  # what verify-plan rebuilds
    xy = PH.nipple[:2] + np.random.default_rng(0).uniform(-0.06, 0.06, (200, 2))
    np.testing.assert_allclose(rebuilt.surface_height(xy), planned.surface_height(xy), atol=1e-9)


def test_a_camera_far_off_its_calibration_is_refused_with_the_reason():
    rgb, depth, _ = _frame(np.radians([4.0, 0.0, 0.0]), [0.0, 0.0, 0.0])
    with pytest.raises(DetectionError, match="recalibrate the camera"):
        perceive(Frame(rgb, depth, D435I, camera_extrinsics()), PlanningConfig())
    planner = Planner(threads=1)
    with pytest.raises(Exception, match="recalibrate the camera"):
        planner.plan(rgb, depth, "rtp")
