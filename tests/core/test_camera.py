"""core.camera: back-projection inverts projection, on pixel lists and grids alike."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from deepmp_edge.core.camera import D435I, Intrinsics, backproject, depth_to_points, pixel_rays, project


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_backproject_inverts_project(seed):
    rng = np.random.default_rng(seed)
    intr = Intrinsics(rng.uniform(300, 900), rng.uniform(300, 900), rng.uniform(100, 500), rng.uniform(100, 400), 640, 480)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.3, 0.3, 20), rng.uniform(0.2, 2.0, 20)])
    np.testing.assert_allclose(backproject(project(pts, intr), pts[:, 2], intr), pts, rtol=1e-12, atol=1e-12)


def test_pixel_rays_on_a_grid_match_the_point_list_and_the_principal_point_is_the_axis():
    v, u = np.mgrid[0:480:40, 0:640:40]
    x, y = pixel_rays(u, v, D435I)
    assert x.shape == u.shape
    depth = np.zeros((480, 640))
    depth[::40, ::40] = 0.5
    pts, uv = depth_to_points(depth, D435I)
    np.testing.assert_allclose(pts, np.column_stack([x.ravel() * 0.5, y.ravel() * 0.5, np.full(uv.shape[0], 0.5)]))
    assert pixel_rays(D435I.cx, D435I.cy, D435I) == (0.0, 0.0)
