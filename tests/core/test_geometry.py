"""core.geometry: the minimum-jerk time law against the quintic solved from its boundary conditions."""

import numpy as np
import pytest

from deepmp_edge.core.geometry import min_jerk, min_jerk_motion


def test_min_jerk_is_the_quintic_with_rest_at_both_ends():
    # independent reference: the quintic p(t) = sum c_k t^k with p(0)=0, p(1)=1 and zero
    # velocity and acceleration at both ends, solved as a linear system
    rows = []
    for t in (0.0, 1.0):
        rows += [[t**k for k in range(6)], [k * t ** (k - 1) if k else 0 for k in range(6)],
                 [k * (k - 1) * t ** (k - 2) if k > 1 else 0 for k in range(6)]]
    c = np.linalg.solve(np.array(rows, float), np.array([0, 0, 0, 1, 0, 0], float))
    t = np.linspace(0, 1, 101)
    np.testing.assert_allclose(min_jerk(t), np.polyval(c[::-1], t), atol=1e-12)
    assert min_jerk(np.array([-0.5, 1.5])).tolist() == [0.0, 1.0]  # clipped outside [0, 1]


def test_min_jerk_motion_starts_and_stops_at_rest():
    q0, q1 = np.zeros(7), np.linspace(-1, 1, 7)
    q = min_jerk_motion(q0, q1, 150)
    assert q.shape == (150, 7)
    np.testing.assert_allclose(q[0], q0)
    np.testing.assert_allclose(q[-1], q1)
    v = np.diff(q, axis=0)
    assert np.abs(v[0]).max() < 1e-4 and np.abs(v[-1]).max() < 1e-4 and np.abs(v).max() > 1e-2
    # a straight line in joint space: every sample is q0 + s (q1 - q0) with one s per sample
    s = (q - q0) / (q1 - q0 + (q1 == q0))
    np.testing.assert_allclose(s[:, [0, 6]], np.repeat(min_jerk(np.linspace(0, 1, 150))[:, None], 2, 1), atol=1e-12)


def test_min_jerk_motion_rejects_mismatched_ends():
    with pytest.raises(ValueError, match="q_goal"):
        min_jerk_motion(np.zeros(7), np.zeros(6))
