"""The refusal thresholds of perception and of the depth scene are config fields, and they act.

``PlanningConfig.phantom_*`` bound the object on the table (:func:`perception.check_phantom`),
``PlanningConfig.scene`` (a :class:`SceneConfig`) the scene built from the depth; both are
recorded in every plan through ``PlanningConfig.to_dict``.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.perception import DetectionError, check_phantom
from deepmp_edge.safety.scene import SceneConfig, SceneError, scene_from_depth
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene


@pytest.fixture(scope="module")
def depth() -> np.ndarray:
    _, d = render_scene(Phantom(0.425, -0.03, 0.3), np.random.default_rng(0))
    return d


def test_default_config_accepts_a_rendered_phantom_within_its_bounds(depth):
    cfg = PlanningConfig()
    shape = check_phantom(depth, D435I, camera_extrinsics(), config=cfg)
    assert cfg.phantom_min_height <= shape.height <= cfg.phantom_max_height
    assert cfg.phantom_min_diameter <= shape.diameter <= cfg.phantom_max_diameter
    assert shape.profile_ratio <= cfg.phantom_max_profile_ratio


@pytest.mark.parametrize("field, edge, words", [
    ("phantom_max_height", lambda s: s.height - 0.005, "mm high"),
    ("phantom_min_height", lambda s: s.height + 0.005, "mm high"),
    ("phantom_max_diameter", lambda s: s.diameter - 0.01, "mm across"),
    ("phantom_min_diameter", lambda s: s.diameter + 0.01, "mm across"),
    ("phantom_max_profile_ratio", lambda s: s.profile_ratio - 0.05, "flat top"),
])
def test_each_phantom_bound_of_the_config_refuses_just_beyond_the_measured_shape(depth, field, edge, words):
    ext = camera_extrinsics()
    shape = check_phantom(depth, D435I, ext)
    cfg = dataclasses.replace(PlanningConfig(), **{field: edge(shape)})
    with pytest.raises(DetectionError, match=words):
        check_phantom(depth, D435I, ext, config=cfg)


def test_scene_config_changes_the_scene_and_its_tilt_bound_refuses(depth):
    ext = camera_extrinsics()
    default = scene_from_depth(depth, D435I, ext)
    same = scene_from_depth(depth, D435I, ext, SceneConfig())
    assert len(same.phantom_faces) == len(default.phantom_faces) > 0
    coarse = scene_from_depth(depth, D435I, ext, SceneConfig(stride=12))
    assert 0 < len(coarse.phantom_faces) < len(default.phantom_faces)
    with pytest.raises(SceneError, match="no horizontal table plane"):
        scene_from_depth(depth, D435I, ext, SceneConfig(max_tilt_deg=-1.0))


def test_the_thresholds_are_recorded_with_the_planning_config():
    d = json.loads(json.dumps(PlanningConfig().to_dict()))
    assert {"phantom_min_height", "phantom_max_height", "phantom_min_diameter", "phantom_max_diameter",
            "phantom_max_profile_ratio"} <= set(d)
    assert d["scene"] == SceneConfig().to_dict() == {"stride": 6, "min_height": 0.004, "max_edge": 0.03,
                                                    "max_tilt_deg": 10.0, "seed": 0, "level": True}
