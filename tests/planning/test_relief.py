"""The skin around the nipple at the depth's full resolution, against the simulator's true phantom
(an independent reference), and the wedge contacts built on it."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.planner import perceive
from deepmp_edge.planning.relief import nipple_relief
from deepmp_edge.planning.values import Frame
from deepmp_edge.planning.via_points import wedge_contacts
from deepmp_edge.sim.phantom import Phantom, surface_height


@pytest.fixture(scope="module")
def scene():
    ph = Phantom(0.47, -0.05, 0.4)
    rgb, depth = render_scene_nominal(ph)
    frame = Frame(image=rgb, depth=depth, intrinsics=D435I, extrinsics=camera_extrinsics())
    return ph, perceive(frame, PlanningConfig())


def render_scene_nominal(ph):
    from deepmp_edge.sim.render import render_scene

    return render_scene(ph, np.random.default_rng(31))


def _ring(ph, r: float, n: int = 24) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return ph.nipple[:2] + r * np.column_stack([np.cos(a), np.sin(a)])


def test_relief_follows_the_true_bump_where_the_scene_raster_cuts_it(scene):
    """Within 6 mm of the nipple the relief is within 0.6 mm of the true skin at the median and
    1.2 mm at worst, and closer to it than the scene's raster, which reads the bump low."""
    ph, per = scene
    xy = np.vstack([ph.nipple[None, :2]] + [_ring(ph, r) for r in (0.002, 0.004, 0.006)])
    true = surface_height(ph, xy[:, 0], xy[:, 1])
    rel = per.relief.sample(np.column_stack([xy, true]))
    ras = per.scene.surface_height(xy)
    assert np.all(np.isfinite(rel))
    err_rel, err_ras = np.abs(rel - true), np.abs(ras - true)
    assert np.median(err_rel) <= 0.0006 and err_rel.max() <= 0.0012, 1000 * err_rel
    assert np.median(err_rel) < np.median(err_ras), (1000 * np.median(err_rel), 1000 * np.median(err_ras))
    assert np.median(ras - true) < -0.0005, 1000 * np.median(ras - true)  # the cut the relief repairs


def test_blend_is_the_relief_inside_and_exactly_the_scene_outside(scene):
    ph, per = scene
    rel = per.relief
    inside = _ring(ph, 0.5 * rel.inner)
    outside = _ring(ph, rel.outer + 0.002)
    zs_in, zs_out = per.scene.surface_height(inside), per.scene.surface_height(outside)
    np.testing.assert_allclose(rel.blend(inside, zs_in), rel.sample(np.column_stack([inside, zs_in])))
    np.testing.assert_array_equal(rel.blend(outside, zs_out), zs_out)
    far = ph.nipple[None, :2] + np.array([[0.2, 0.2]])  # outside the pixel window: the scene's
    np.testing.assert_array_equal(rel.blend(far, np.array([0.123])), [0.123])


def test_relief_ignores_invalid_depth():
    """Holes (depth 0) are left out of the average; a pixel with too few valid neighbours is NaN."""
    ph = Phantom(0.47, -0.05, 0.4)
    _, depth = render_scene_nominal(ph)
    ext = camera_extrinsics()
    from deepmp_edge.core.camera import project, transform_points

    pix = project(transform_points(np.linalg.inv(ext), ph.nipple[None]), D435I)[0]
    holed = depth.copy()
    u, v = int(round(pix[0])), int(round(pix[1]))
    holed[v - 3:v + 4, u - 3:u + 4] = 0.0
    full = nipple_relief(depth, D435I, ext, pix, ph.nipple[:2])
    rel = nipple_relief(holed, D435I, ext, pix, ph.nipple[:2])
    assert np.isnan(rel.sample(ph.nipple[None])[0])
    ring = np.column_stack([_ring(ph, 0.008), np.full(24, ph.nipple[2])])
    np.testing.assert_allclose(rel.sample(ring), full.sample(ring), atol=1e-12)


def test_wedge_contacts_press_the_relief_and_read_in_contact_on_the_scene(scene):
    """Near the nipple the contacts are ``wedge_indentation`` below the relief (further only where
    the scene would read them shallower than ``min_scene_indentation``); far from it, below the
    scene's skin exactly as before."""
    ph, per = scene
    cfg = PlanningConfig()
    xy = ph.nipple[:2] + np.linspace(0.0, 0.04, 21)[:, None] * np.array([[1.0, 0.0]])
    normal = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    points, skin = wedge_contacts(per, np.column_stack([xy, per.scene.surface_height(xy)]), normal, cfg)
    depth_scene = per.scene.normal_depth(points)
    near = np.linalg.norm(xy - ph.nipple[:2], axis=1) < per.relief.inner
    assert np.all(depth_scene[near] >= cfg.min_scene_indentation - 1e-9), 1000 * depth_scene[near]
    assert np.all(skin[near, 2] - points[near, 2] >= cfg.wedge_indentation - 1e-12)
    assert np.all(skin[near, 2] - points[near, 2] <= cfg.wedge_indentation + cfg.max_extra_indentation + 1e-12)
    far = np.linalg.norm(xy - ph.nipple[:2], axis=1) > per.relief.outer
    np.testing.assert_allclose(skin[far, 2], per.scene.surface_height(xy[far]))
    np.testing.assert_allclose(points[far, 2], skin[far, 2] - cfg.wedge_indentation)
    true = surface_height(ph, points[near, 0], points[near, 1])
    assert np.all(true - points[near, 2] <= cfg.wedge_indentation + 0.0025), 1000 * (true - points[near, 2])
