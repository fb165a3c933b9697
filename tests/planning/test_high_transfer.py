"""A re-posture made high above the skin (:func:`transfer.high_transfer_trajectory`), the transfer an
exam falls back on when the hovering one is refused: on the synthetic dome, between a contact
and the same contact on the other wrist branch (joints 5 and 7 half a turn round)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers import dome_scene

from deepmp_edge import safety
from deepmp_edge.core.robot import forward_kinematics, inverse_kinematics
from deepmp_edge.planning import transfer
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.via_points import _wrist_flipped
from deepmp_edge.sim.dome import contact_pose, dome_height


@pytest.fixture(scope="module")
def postures():
    q_from = contact_pose(0.002)
    p, r = forward_kinematics(q_from)
    q_to = inverse_kinematics(p, axis=r[:, 2], q0=_wrist_flipped(q_from))
    assert np.max(np.abs(q_to - q_from)) > 2.0  # another configuration of the wrist
    return q_from, q_to


def test_it_rises_turns_high_and_comes_down_on_the_goal(postures):
    q_from, q_to = postures
    cfg = PlanningConfig()
    q = transfer.high_transfer_trajectory(q_from, q_to, dome_scene(), cfg, 150)
    assert q.shape == (150, 7)
    np.testing.assert_array_equal(q[0], q_from)
    np.testing.assert_array_equal(q[-1], q_to)
    p, r = forward_kinematics(q)
    n_v = 150 // 4
    for ends, q_end in ((slice(0, n_v), q_from), (slice(150 - n_v, 150), q_to)):  # straight up, straight down
        p_end, r_end = forward_kinematics(q_end)
        np.testing.assert_allclose(p[ends, :2], np.broadcast_to(p_end[:2], (n_v, 2)), atol=2e-3)
        assert np.max(p[ends, 2]) >= p_end[2] + cfg.repose_height - 2e-3
    middle = q[n_v:150 - n_v]  # on the straight joint line between the postures above the contacts
    d = q[150 - n_v] - q[n_v - 1]
    off = (middle - q[n_v - 1]) - ((middle - q[n_v - 1]) @ d / (d @ d))[:, None] * d
    assert np.max(np.abs(off)) < 1e-9
    # the wrist's half turn swings the finger's length round: raised until it clears by the hover
    assert np.min(p[n_v:150 - n_v, 2] - dome_height(p[n_v:150 - n_v, :2])) >= cfg.hover - 1e-3


def test_the_safety_stage_accepts_it_when_the_hovering_transfer_is_refused(postures, monkeypatch):
    """The exam's wiring: the two hovering variants refused (here by replacing them with a path
    through the dome), the high re-posture is planned, passes the full safety stage, and ends
    exactly on the goal posture."""
    q_from, q_to = postures
    scene = dome_scene()

    def through_the_dome(q0, q1, scene, config, n_samples, descent_on_goal=False):
        return np.linspace(q0, q1, n_samples)  # the straight joint line: the finger sweeps the skin

    monkeypatch.setattr(transfer, "transfer_trajectory", through_the_dome)
    plan = transfer.plan_transfer(q_from, q_to, scene, safety.SafetyConfig.load(), PlanningConfig())
    assert plan.task == "transfer" and plan.safe.report.passed
    assert np.max(np.abs(plan.safe.q[-1] - q_to)) <= transfer.EXACT_STATE
    with pytest.raises(safety.PlanRefused):  # the replaced path itself is refused
        transfer.plan_transfer(q_from, q_to, scene, safety.SafetyConfig.load(),
                           PlanningConfig(repose_height=-0.05))


def _transfer(q_from, q_to, config):
    return transfer.plan_transfer(q_from, q_to, dome_scene(), safety.SafetyConfig.load(), config)


def test_a_slow_hovering_re_posture_is_replaced_by_the_shorter_high_one():
    """Between contacts 4 cm apart on the dome, the goal on the other wrist branch: the hovering
    transfer is accepted but swings the arm round with the finger near the skin, at the contact
    speed cap; the high one is planned as well and, being shorter, kept."""
    q_from = contact_pose(0.002, 0.02)
    p, r = forward_kinematics(contact_pose(0.002, -0.02))
    q_to = inverse_kinematics(p, axis=r[:, 2], q0=_wrist_flipped(q_from))
    cfg = PlanningConfig()
    hovering = _transfer(q_from, q_to, replace(cfg, slow_transfer=np.inf))
    kept = _transfer(q_from, q_to, cfg)
    assert hovering.promp.n_basis == cfg.wedge_basis and hovering.safe.duration > cfg.slow_transfer
    assert kept.safe.report.passed and kept.safe.duration < hovering.safe.duration
    assert kept.promp.n_basis == cfg.transfer_basis[0]
    rise = forward_kinematics(kept.safe.q[::50])[0][:, 2].max() - forward_kinematics(q_from)[0][2]
    assert rise >= 3 * cfg.hover  # it went high, not hovering
    assert np.max(np.abs(kept.safe.q[-1] - q_to)) <= transfer.EXACT_STATE


def test_a_quick_transfer_is_planned_once():
    """A transfer within one arm configuration lasts a few seconds: it stays as it is, bit for bit."""
    q_from, q_to = contact_pose(0.002, 0.0), contact_pose(0.002, 0.02)
    cfg = PlanningConfig()
    kept = _transfer(q_from, q_to, cfg)
    assert kept.safe.duration <= cfg.slow_transfer
    np.testing.assert_array_equal(kept.safe.q, _transfer(q_from, q_to, replace(cfg, slow_transfer=np.inf)).safe.q)


def test_a_transfer_that_lands_deeper_than_its_contact_is_planned_another_way(monkeypatch):
    """A hovering transfer whose descent overshoots: the finger comes down 3 mm below the
    contact it lands on, then back up to it (its last 40 of 150 path samples). The safety stage accepts it (5 mm into the skin,
    within 8 mm, at the end), but it presses deeper than either contact: the next way is taken,
    one that keeps to them."""
    q_from, q_to = contact_pose(0.002, 0.0), contact_pose(0.002, 0.02)
    scene, cfg = dome_scene(), PlanningConfig()
    real = transfer.transfer_trajectory

    def overshooting(q0, q1, scene, config, n_samples, descent_on_goal=False):
        q = real(q0, q1, scene, config, n_samples, descent_on_goal=descent_on_goal)
        p, r = forward_kinematics(q1)
        top = forward_kinematics(q[n_samples - 40])[0][2] - p[2]  # the descent's last 40 samples: down past it, back up
        dz = np.r_[np.linspace(top, -0.003, 30), np.linspace(-0.003, 0.0, 10)]
        for j, h in zip(range(n_samples - 40, n_samples - 1), dz):
            q[j] = inverse_kinematics(p + np.array([0.0, 0.0, h]), rotation=r, q0=q[j])
        return q

    monkeypatch.setattr(transfer, "transfer_trajectory", overshooting)
    dipping = _transfer(q_from, q_to, replace(cfg, transfer_press_margin=np.inf))
    assert dipping.promp.n_basis == cfg.wedge_basis and dipping.safe.report.passed
    assert transfer.press_excess(scene, dipping.safe.q) > 2 * cfg.transfer_press_margin
    kept = _transfer(q_from, q_to, cfg)
    assert kept.safe.report.passed and transfer.press_excess(scene, kept.safe.q) <= cfg.transfer_press_margin
    assert np.max(np.abs(kept.safe.q[-1] - q_to)) <= transfer.EXACT_STATE


def test_press_excess_is_the_dip_below_the_deeper_contact():
    q_from, q_to = contact_pose(0.002, 0.0), contact_pose(0.004, 0.0)  # lifts off 2 mm deep, lands 4 mm deep
    scene = dome_scene()
    path = np.linspace(q_from, q_to, 3001)
    assert transfer.press_excess(scene, path) < 2e-4  # no deeper than the deeper contact on the way
    deeper = np.vstack([path, np.linspace(q_to, contact_pose(0.006, 0.0), 500), np.linspace(contact_pose(0.006, 0.0), q_to, 500)])
    assert transfer.press_excess(scene, deeper) == pytest.approx(0.002, abs=2e-4)
