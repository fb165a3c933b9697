"""Panda model: limits, frames, FK against Franka's DH parameters, IK round trips."""

import numpy as np
import pytest

from deepmp_edge.core import robot
from deepmp_edge.core.joints import JOINT_NAMES


def dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange pose from Franka's published modified-DH table (independent of the URDF)."""
    a = [0, 0, 0, 0.0825, -0.0825, 0, 0.088, 0]
    d = [0.333, 0, 0.316, 0, 0.384, 0, 0, 0.107]
    alpha = [0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, 0]
    theta = list(q) + [0.0]
    t = np.eye(4)
    for ai, di, al, th in zip(a, d, alpha, theta):
        ca, sa, ct, st = np.cos(al), np.sin(al), np.cos(th), np.sin(th)
        t = t @ np.array(
            [[ct, -st, 0, ai], [st * ca, ct * ca, -sa, -di * sa], [st * sa, ct * sa, ca, di * ca], [0, 0, 0, 1]]
        )
    return t


def test_limits_come_from_the_urdf_and_franka_spec():
    lim = robot.load_panda().limits
    np.testing.assert_allclose(lim.lower, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    np.testing.assert_allclose(lim.upper, [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    np.testing.assert_allclose(lim.velocity, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_allclose(lim.acceleration, [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_allclose(lim.jerk, [7500, 3750, 5000, 6250, 7500, 10000, 10000])
    assert tuple(robot.load_panda().model.names[1:]) == JOINT_NAMES
    assert np.all((robot.HOME > lim.lower) & (robot.HOME < lim.upper))


def test_files_come_from_the_installed_package():
    urdf, srdf, share = robot.panda_files()
    assert urdf.is_file() and srdf.is_file()
    assert "example-robot-data" in str(urdf) and urdf.is_relative_to(share)


def test_forward_kinematics_matches_franka_dh_parameters():
    rng = np.random.default_rng(0)
    lim = robot.load_panda().limits
    qs = np.vstack([robot.HOME, np.zeros(7) + [0, 0, 0, -1.5, 0, 1.5, 0], rng.uniform(lim.lower, lim.upper, (6, 7))])
    pos, rot = robot.forward_kinematics(qs, "panda_link8")
    for q, p, r in zip(qs, pos, rot):
        t = dh_flange(q)
        np.testing.assert_allclose(p, t[:3, 3], atol=1e-6)
        np.testing.assert_allclose(r, t[:3, :3], atol=1e-6)


def test_home_camera_looks_down_at_the_table_and_contact_is_below_the_hand():
    cam = robot.frame_pose(robot.HOME, robot.CAMERA_FRAME)
    np.testing.assert_allclose(cam[:3, 2], [0, 0, -1], atol=1e-3)
    np.testing.assert_allclose(cam[:3, 3], [0.48, -0.08, 0.55], atol=1e-3)
    p_contact, r_contact = robot.forward_kinematics(robot.HOME)
    p_hand, _ = robot.forward_kinematics(robot.HOME, "panda_hand")
    assert p_contact[2] < p_hand[2] - 0.1
    np.testing.assert_allclose(r_contact[:, 2], [0, 0, -1], atol=1e-3)


def test_fk_is_batched_over_a_trajectory():
    q = np.linspace(robot.HOME, robot.HOME + 0.2, 40)
    pos, rot = robot.forward_kinematics(q)
    assert pos.shape == (40, 3) and rot.shape == (40, 3, 3)
    p5, r5 = robot.forward_kinematics(q[5])
    np.testing.assert_allclose(pos[5], p5)
    np.testing.assert_allclose(rot[5], r5)


@pytest.mark.parametrize("target", [(0.45, -0.05, 0.06), (0.55, 0.08, 0.04), (0.40, -0.23, 0.05)])
def test_ik_round_trips_fk_with_the_approach_axis(target):
    q = robot.inverse_kinematics(np.array(target), axis=np.array([0.0, 0.0, -1.0]))
    lim = robot.load_panda().limits
    assert np.all((q >= lim.lower) & (q <= lim.upper))
    p, r = robot.forward_kinematics(q)
    np.testing.assert_allclose(p, target, atol=1e-4)
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-3)


def test_ik_full_rotation_round_trip():
    rng = np.random.default_rng(1)
    q_true = robot.HOME + rng.uniform(-0.3, 0.3, 7)
    t = robot.frame_pose(q_true, robot.CONTACT_FRAME)
    q = robot.inverse_kinematics(t[:3, 3], rotation=t[:3, :3])
    np.testing.assert_allclose(robot.frame_pose(q, robot.CONTACT_FRAME), t, atol=2e-4)


def test_ik_reports_failure_for_an_unreachable_target():
    with pytest.raises(robot.IKError, match="did not converge") as info:
        robot.inverse_kinematics(np.array([1.5, 0.0, 0.3]), axis=np.array([0.0, 0.0, -1.0]))
    assert info.value.residual > 0.1


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="q"):
        robot.forward_kinematics(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="position"):
        robot.inverse_kinematics(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="frame"):
        robot.forward_kinematics(robot.HOME, "no_such_frame")
