"""Where each dataset puts the phantom: a scene is drawn (:func:`deepmp_edge.sim.domain.draw_scene`)
and redrawn until the phantom is wholly in the camera's view (:data:`MARGIN_PX` px margin).

- RTP-RGBD (:func:`rtp_scene`): the phantom centre (the nipple) uniform in its region's disc
  (:data:`~deepmp_edge.sim.demonstrations.RTP_REGIONS`), yaw uniform.
- WPP (:func:`wpp_scene`): the fixed pose of one of the configurations I-IV
  (:data:`~deepmp_edge.sim.demonstrations.WPP_CONFIGURATIONS`) up to the domain's jitter.
- RTP-RGB (:func:`rgb_scene`): the phantom on a square base plate (half side :data:`RGB_BASE_HALF`).
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.camera import D435I, project, transform_points
from deepmp_edge.sim.demonstrations import RTP_REGIONS, WPP_CONFIGURATIONS
from deepmp_edge.sim.domain import Domain, SceneDraw, draw_phantom, draw_scene
from deepmp_edge.sim.phantom import Phantom

__all__ = ["MARGIN_PX", "RGB_BASE_HALF", "in_view", "phantom_outline", "rgb_scene", "rtp_scene", "scene_in_view",
           "wpp_scene"]

#: Half side of the RTP-RGB base plate, metres.
RGB_BASE_HALF = 0.085
#: The phantom stays this many pixels inside the image.
MARGIN_PX = 4


def in_view(points: np.ndarray, ext_inv: np.ndarray, margin: int = MARGIN_PX) -> bool:
    """Whether every point (K, 3) projects at least ``margin`` px inside the image of camera ``inv(ext_inv)``."""
    uv = project(transform_points(ext_inv, points), D435I)
    return bool(np.all(np.isfinite(uv)) and np.all(uv >= margin)
                and np.all(uv[:, 0] <= D435I.width - 1 - margin) and np.all(uv[:, 1] <= D435I.height - 1 - margin))


def phantom_outline(ph: Phantom) -> np.ndarray:
    """Points bounding the phantom's image: its edge ellipse (or plate corners) and apex."""
    if ph.base_half is not None:
        c = ph.corners()
        return np.concatenate([c, c * [1, 1, 0], ph.nipple[None]])
    th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    semi = np.where(np.cos(th) >= 0, ph.semi_a, ph.semi_back)
    xy = np.column_stack([semi * np.cos(th), ph.semi_b * np.sin(th)]) @ ph.rotation.T + [ph.x, ph.y]
    return np.concatenate([np.column_stack([xy, np.zeros(len(th))]), ph.nipple[None]])


def scene_in_view(scene: SceneDraw, margin_extra: int = 0) -> bool:
    """Whether the scene's phantom is in its true camera's view (a wider margin under lens distortion)."""
    margin = MARGIN_PX + margin_extra + int(np.ceil(300 * abs(scene.style.distortion[0])))
    return in_view(phantom_outline(scene.phantom), np.linalg.inv(scene.true_extrinsics), margin)


def rtp_scene(rng: np.random.Generator, region: str, dom: Domain, ext: np.ndarray, calib) -> SceneDraw:
    """An RTP-RGBD scene: the phantom centre uniform in region ``region``'s disc, yaw uniform."""
    reg = RTP_REGIONS[region]
    for _ in range(1000):
        r, a = reg.radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        ph, params = draw_phantom(rng, dom, reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a),
                                  rng.uniform(-np.pi, np.pi))
        scene = draw_scene(rng, dom, ph, ext, params, calib)
        if scene_in_view(scene):
            return scene
    raise RuntimeError(f"region {region}: no phantom pose fits in the camera view")


def rgb_scene(rng: np.random.Generator, dom: Domain, ext: np.ndarray, calib) -> SceneDraw:
    """An RTP-RGB scene: the phantom on its base plate where the whole plate is in view, yaw within +-30 deg."""
    for _ in range(1000):
        ph, params = draw_phantom(rng, dom, rng.uniform(0.30, 0.66), rng.uniform(-0.33, 0.17),
                                  rng.uniform(-np.pi / 6, np.pi / 6), base_half=RGB_BASE_HALF)
        scene = draw_scene(rng, dom, ph, ext, params, calib)
        if scene_in_view(scene):
            return scene
    raise RuntimeError("rtp-rgb: no phantom pose fits in the camera view")


def wpp_scene(rng: np.random.Generator, configuration: str, dom: Domain, ext: np.ndarray, calib) -> SceneDraw:
    """A WPP scene: configuration ``configuration``'s phantom pose up to the domain's jitter."""
    x, y, yaw = WPP_CONFIGURATIONS[configuration]
    for _ in range(1000):
        j = np.clip(rng.normal(0.0, dom.wpp_pose_jitter, 2), -2.5 * dom.wpp_pose_jitter, 2.5 * dom.wpp_pose_jitter)
        dyaw = float(np.clip(rng.normal(0.0, dom.wpp_yaw_jitter), -2.5 * dom.wpp_yaw_jitter, 2.5 * dom.wpp_yaw_jitter))
        ph, params = draw_phantom(rng, dom, x + j[0], y + j[1], yaw + dyaw)
        scene = draw_scene(rng, dom, ph, ext, params, calib)
        if scene_in_view(scene):
            return scene
    raise RuntimeError(f"wpp configuration {configuration}: no phantom pose fits in the camera view")
