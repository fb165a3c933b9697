"""A wedge conditioned on the chain solved backwards from its end, where the forward chain meets
a joint limit (:func:`deepmp_edge.planning.via_points.condition_wpp`'s ``backward``)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import IKError, forward_kinematics
from deepmp_edge.planning import surface
from deepmp_edge.planning.conditioning import prior_covariance
from deepmp_edge.planning.planner import Planner, wedge_goal
from deepmp_edge.planning.via_points import condition_wpp, wedge_start_states
from deepmp_edge.sim.demonstrations import wpp_phantom
from deepmp_edge.sim.render import render_scene


@pytest.fixture(scope="module")
def wedge():
    pl = Planner(model="cnn_residual", threads=1)
    rgb, depth = render_scene(wpp_phantom("II"), np.random.default_rng(5))
    per = pl.perceive(pl.frame(rgb, depth, "rtp"), "rtp")
    nipple_q = pl.plan(rgb, depth, "rtp", perception=per).safe.q[-1]
    goal, pixel = wedge_goal(per, 1)
    pred = pl.predict(per, "wpp", pixel, nipple_q)
    cov = prior_covariance(pred.card.residual_cov, pred.card.promp, pl.config.prior_floor_std, pl.config.prior_length)
    alt, chain = next(wedge_start_states(pred, per, goal, pl.config))
    return pl, per, pred, goal, cov, alt, chain


def test_a_start_candidate_comes_with_its_chain_to_the_wedges_end(wedge):
    pl, per, _, goal, _, alt, chain = wedge
    assert chain.shape == (pl.config.wedge_knots, 7)
    np.testing.assert_array_equal(chain[0], alt)
    end = surface.skin_contact(per.scene, goal[None, :2], pl.config.wedge_indentation, pl.config.normal_span).point[0]
    # at the end (pressed along the unsmoothed normal), up to the patch's easing back along the finger
    assert np.linalg.norm(forward_kinematics(chain[-1])[0] - end) < pl.config.max_patch_depth
    assert np.max(np.abs(np.diff(chain, axis=0))) <= 0.7  # one IK branch all along


def test_the_backward_chain_is_used_only_where_the_forward_one_fails(wedge, monkeypatch):
    pl, per, pred, goal, cov, alt, chain = wedge
    w_fwd, steps_fwd, *_ = condition_wpp(pred, per, alt, goal, pl.config, cov, backward=chain)
    assert "backwards" not in steps_fwd[0].detail  # the forward chain holds: the backward one is not used

    def pinned(q_start, contact, rotations, rest_gain, max_jump=0.7):
        raise IKError("wedge knot 9 of 23: no joint-limit-respecting posture continues the chain", 0.1, q_start)

    monkeypatch.setattr(surface, "surface_knots", pinned)
    with pytest.raises(IKError):
        condition_wpp(pred, per, alt, goal, pl.config, cov)
    w, steps, task_goal, fine, _ = condition_wpp(pred, per, alt, goal, pl.config, cov, backward=chain)
    assert "backwards" in steps[0].detail
    q = promp.weights_to_trajectory(w, fine)
    idx = np.unique(np.round(np.linspace(0, len(q) - 1, pl.config.wedge_knots)).astype(int))
    np.testing.assert_allclose(q[idx], chain, atol=1e-2)  # through the backward knots
    np.testing.assert_allclose(q[0], alt, atol=1e-4)  # from the robot's state
    elsewhere = chain.copy()
    elsewhere[0] += 0.01
    with pytest.raises(IKError):  # a chain that does not start where the robot is: not used
        condition_wpp(pred, per, alt, goal, pl.config, cov, backward=elsewhere)
