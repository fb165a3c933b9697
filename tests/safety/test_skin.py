"""The contact skin (:mod:`deepmp_edge.safety.skin`) against the simulator's true phantom (an
independent reference): nearer the true skin than the scene where the scene fills the depth's
holes, the scene itself elsewhere, and the same whether the planner or the plan-file gate builds
it from the depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.core.camera import D435I, camera_extrinsics, project, transform_points
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.planner import perceive
from deepmp_edge.planning.values import Frame
from deepmp_edge.safety.scene import Scene, scene_from_depth
from deepmp_edge.safety.skin import HOLE_TOLERANCE, ContactSkin, HoleSkin, contact_skin_from_depth
from deepmp_edge.sim.phantom import surface_height

SEEDS = (11, 13, 14, 15)


@pytest.fixture(scope="module")
def frames():
    out = []
    for seed in SEEDS:
        ph, rgb, depth = draw_task_scene(np.random.default_rng(seed), "train", False)
        per = perceive(Frame(image=rgb, depth=depth, intrinsics=D435I, extrinsics=camera_extrinsics()), PlanningConfig())
        out.append((ph, depth, per))
    return out


def _flank(ph, per, depth):
    """True skin points more than 15 mm up the dome (P, 3), and the share of valid depth pixels in
    the 7 x 7 around each one's pixel (P,)."""
    gx, gy = np.meshgrid(np.arange(-0.07, 0.07, 0.0015), np.arange(-0.07, 0.07, 0.0015))
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + ph.nipple[:2]
    h = surface_height(ph, xy[:, 0], xy[:, 1])
    p = np.column_stack([xy, h])[h - ph.base_top > 0.015]
    uv = np.round(project(transform_points(np.linalg.inv(per.frame.extrinsics), p), D435I)).astype(int)
    share = cv2.boxFilter((depth > 0).astype(np.float64), -1, (7, 7), borderType=cv2.BORDER_CONSTANT)
    return p, share[uv[:, 1], uv[:, 0]]


def test_beside_the_depths_holes_the_contact_skin_reads_the_skin_as_the_whole_depth_does(frames):
    """The depth reads the silicone too far (the scene's skin 1-2 mm under the true one where the
    depth is whole). Where fewer than 60 % of the pixels around a flank point are valid, the scene
    (its holes filled towards the camera) reads it more than 2.5 mm higher than that (the wedges
    planned there end in the air); the contact skin within 1 mm of it, as its wedges are planned
    for. Where the depth is whole, the contact skin is the scene's, to the bit."""
    holes_scene, holes_skin, whole, same = [], [], [], []
    for ph, depth, per in frames:
        p, share = _flank(ph, per, depth)
        skin = ContactSkin(per.scene, per.hole_skin)
        zs, zc = per.scene.surface_height(p[:, :2]), skin.surface_height(p[:, :2])
        hole, full = share < 0.6, share >= 0.999
        holes_scene.append(zs[hole] - p[hole, 2])
        holes_skin.append(zc[hole] - p[hole, 2])
        whole.append(zs[full] - p[full, 2])
        same.append(zc[full] == zs[full])
    hs, hc, w, same = map(np.concatenate, (holes_scene, holes_skin, whole, same))
    assert len(hs) >= 200, "the frames must show holes on the flank"
    bias = np.median(w)
    assert -0.003 < bias < 0.0
    assert np.median(hs) - bias > 0.0025
    assert abs(np.median(hc) - bias) < 0.001
    assert same.mean() >= 0.99


def test_the_gate_rebuilds_the_planners_contact_skin_from_the_depth(frames):
    """verify-plan judges contacts on the skin the planner judged them on: rebuilt from the depth
    and the calibrated camera alone (the pose corrected against the table), the same heights."""
    for ph, depth, per in frames[:2]:
        p, _ = _flank(ph, per, depth)
        scene = scene_from_depth(depth, D435I, camera_extrinsics())
        gate = contact_skin_from_depth(depth, D435I, camera_extrinsics(), scene)
        np.testing.assert_allclose(gate.surface_height(p[:, :2]),
                                   ContactSkin(per.scene, per.hole_skin).surface_height(p[:, :2]), atol=1e-9)


def _flat_scene(z: float) -> Scene:
    """A 0.2 m square slab with its top at ``z`` (m) on a table at 0."""
    x, y = np.meshgrid(np.linspace(0.3, 0.5, 11), np.linspace(-0.1, 0.1, 11))
    v = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])
    i = np.arange(121).reshape(11, 11)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return Scene(0.0, v, np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])]))


def test_the_fitted_plane_replaces_the_scene_only_where_it_lies_more_than_the_tolerance_below():
    """A slab 50 mm high; the fit (a camera 0.5 m straight above) reads 48 mm over its left half
    and 49.5 mm over its right: the contact skin is 48 mm on the left only, where the scene is
    more than HOLE_TOLERANCE higher, and a point 3 mm under the slab's top is 1 mm deep there."""
    scene = _flat_scene(0.05)
    ext = np.eye(4)
    ext[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    ext[:3, 3] = [0.4, 0.0, 0.55]
    u = np.arange(D435I.width)
    left = (u - D435I.cx) / D435I.fx * 0.5 + 0.4 < 0.4  # base x below the slab's middle
    height = np.where(left[None, :], 0.048, 0.0495) * np.ones((D435I.height, 1))
    assert 0.002 > HOLE_TOLERANCE > 0.0005
    skin = ContactSkin(scene, HoleSkin(height=height, box=(0, 0), intrinsics=D435I, extrinsics=ext))
    xy = np.array([[0.37, 0.0], [0.43, 0.0]])
    np.testing.assert_allclose(skin.surface_height(xy), [0.048, 0.05], atol=1e-9)
    np.testing.assert_allclose(skin.normal_depth(np.array([[0.37, 0.02, 0.047]])), [0.001], atol=1e-6)
    assert ContactSkin(scene, None).surface_height(xy).tolist() == scene.surface_height(xy).tolist()
