"""surface.wedge_rotations vectorised over the knots: the per-knot loop's frames to the bit."""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.robot import HOME, forward_kinematics
from deepmp_edge.planning.surface import level_y, wedge_rotations


def _loop_reference(start_rot, normals, direction, turn_fraction=0.5):
    y0 = np.asarray(start_rot, dtype=float)[:, 1]
    yt = level_y(direction, y0)
    k = len(normals)
    out = np.empty((k, 3, 3))
    for i in range(k):
        w = min(1.0, (i / max(k - 1, 1)) / turn_fraction)
        z = -normals[i]
        y = (1 - w) * y0 + w * yt
        y = y - (y[0] * z[0] + y[1] * z[1] + y[2] * z[2]) * z
        y /= np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
        out[i] = np.column_stack([np.cross(y, z), y, z])
    return out


def test_wedge_rotations_equal_the_per_knot_loop_and_are_rotations():
    rng = np.random.default_rng(0)
    for k in (1, 2, 7, 25):
        n = rng.normal(size=(k, 3))
        n[:, 2] = np.abs(n[:, 2]) + 1.0
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        r0 = forward_kinematics(HOME + rng.normal(0.0, 0.3, 7))[1]
        d = rng.normal(size=2)
        for tf in (0.3, 0.5, 1.0):
            got = wedge_rotations(r0, n, d, tf)
            np.testing.assert_array_equal(got, _loop_reference(r0, n, d, tf))
            np.testing.assert_allclose(np.einsum("kji,kjl->kil", got, got), np.broadcast_to(np.eye(3), got.shape),
                                       atol=1e-12)
            np.testing.assert_allclose(got[:, :, 2], -n, atol=0)  # the finger along minus the normal
