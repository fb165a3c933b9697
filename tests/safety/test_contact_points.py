"""safety.robot_geometry.contact_points: the contact point of many configurations at once is the
one pinocchio's forward kinematics gives for each."""

from __future__ import annotations

import numpy as np

from deepmp_edge.core.robot import HOME, forward_kinematics
from deepmp_edge.safety.robot_geometry import contact_points


def test_it_is_forward_kinematics_batched_across_blocks():
    q = HOME + np.random.default_rng(11).normal(0.0, 0.8, (20, 7))
    ref = forward_kinematics(q)[0]
    np.testing.assert_allclose(contact_points(q), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(contact_points(q, block=7), ref, rtol=0, atol=1e-12)  # 7 + 7 + 6
    np.testing.assert_allclose(contact_points(q[0]), ref[:1], rtol=0, atol=1e-12)  # one configuration (7,)


def test_no_configuration_gives_no_point():
    assert contact_points(np.zeros((0, 7))).shape == (0, 3)
