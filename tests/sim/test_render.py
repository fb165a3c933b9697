"""The analytic phantom and the CPU renderer."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I, camera_extrinsics, project, transform_points
from deepmp_edge.sim.render import LABEL_PHANTOM, LABEL_TABLE, Box, render, render_scene
from deepmp_edge.sim.phantom import (
    TABLE_HEIGHT,
    Phantom,
    edge_distance,
    patch_normal,
    phantom_mesh,
    surface_gradient,
    surface_height,
    surface_normal,
)

PH = Phantom(0.47, -0.06, 0.4)


def test_phantom_has_the_stated_size():
    assert PH.nipple[2] == pytest.approx(0.061, abs=2e-3)
    assert 0.13 <= 2 * min(PH.semi_a, PH.semi_b) and 2 * max(PH.semi_a, PH.semi_b) <= 0.15
    far = surface_height(PH, np.array([PH.x + 0.2]), np.array([PH.y]))
    assert far[0] == TABLE_HEIGHT
    # the dome meets the table at its edge, at every angle
    for a in np.linspace(0, 2 * np.pi, 9):
        r = edge_distance(PH, a)
        z = surface_height(PH, PH.x + (r - 1e-4) * np.cos(a), PH.y + (r - 1e-4) * np.sin(a))
        assert z == pytest.approx(TABLE_HEIGHT, abs=1e-6)


def test_normal_matches_the_finite_difference_gradient():
    rng = np.random.default_rng(0)
    x = PH.x + rng.uniform(-0.06, 0.06, 50)
    y = PH.y + rng.uniform(-0.06, 0.06, 50)
    e = 1e-6
    gx = (surface_height(PH, x + e, y) - surface_height(PH, x - e, y)) / (2 * e)
    gy = (surface_height(PH, x, y + e) - surface_height(PH, x, y - e)) / (2 * e)
    ax, ay = surface_gradient(PH, x, y)
    np.testing.assert_allclose(ax, gx, atol=1e-5)
    np.testing.assert_allclose(ay, gy, atol=1e-5)
    n = surface_normal(PH, x, y)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(n[:, 0] / n[:, 2], -gx, atol=1e-5)
    # the patch normal ignores only the nipple: equal away from it, vertical at the apex
    far = np.hypot(x - PH.x, y - PH.y) > 0.03
    np.testing.assert_allclose(patch_normal(PH, x[far], y[far]), n[far], atol=1e-6)
    np.testing.assert_allclose(patch_normal(PH, PH.x, PH.y), [0, 0, 1], atol=1e-12)


def test_mesh_is_closed_and_lies_on_the_surface():
    v, f = phantom_mesh(PH)
    assert 2000 <= len(f) <= 5000
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # every edge shared by exactly two faces: watertight
    top = v[v[:, 2] > 1e-9]
    np.testing.assert_allclose(top[:, 2], surface_height(PH, top[:, 0], top[:, 1]), atol=1e-9)
    v2, f2 = phantom_mesh(Phantom(0.5, 0.0, 0.2, base_half=0.085))
    assert len(f2) == len(f) + 12 and v2[:, 2].max() == pytest.approx(v[:, 2].max() + 0.012)


def test_render_labels_depth_and_colour_of_the_phantom():
    out = render(PH, np.random.default_rng(1))
    assert out.rgb.shape == (480, 640, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (480, 640) and out.depth.dtype == np.float32
    cam = transform_points(np.linalg.inv(camera_extrinsics()), PH.nipple[None])
    u, v = np.rint(project(cam, D435I)[0]).astype(int)
    assert out.label[v, u] == LABEL_PHANTOM and out.label[5, 5] == LABEL_TABLE
    assert out.clean_depth[v, u] == pytest.approx(cam[0, 2], abs=2e-4)
    # the phantom area is about the dome's footprint seen from 0.5 m
    px = np.count_nonzero(out.label == LABEL_PHANTOM)
    expected = np.pi * PH.semi_a * PH.semi_b * (D435I.fx / 0.53) ** 2
    assert 0.8 * expected < px < 1.2 * expected


def test_same_generator_state_renders_the_same_frame_and_another_differs():
    a = render_scene(PH, np.random.default_rng(3))
    b = render_scene(PH, np.random.default_rng(3))
    c = render_scene(PH, np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert np.abs(a[0].astype(int) - c[0].astype(int)).mean() > 2


def test_bare_table_and_a_box_instead_of_the_phantom():
    rgb, depth = render_scene(None, np.random.default_rng(0))
    valid = depth[depth > 0]
    assert abs(np.median(valid) - camera_extrinsics()[2, 3]) < 2e-3 and valid.std() < 3e-3
    box = Box(0.48, -0.08, 0.3, (0.12, 0.08, 0.06), (0.2, 0.3, 0.7))
    out = render(None, np.random.default_rng(0), clutter=[box])
    assert np.count_nonzero(out.label == 3) > 5000 and np.count_nonzero(out.label == LABEL_PHANTOM) == 0
    centre = out.clean_depth[240, 320]
    assert centre == pytest.approx(camera_extrinsics()[2, 3] - 0.06, abs=1e-6)
    blue = out.rgb[out.label == 3].mean(axis=0)
    assert blue[2] > blue[0]
