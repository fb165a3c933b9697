"""Conditioning the predicted ProMP on measured via-points (deepmp_edge.planning.conditioning)."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.planning.conditioning import ConditioningStep, condition_on_via_points, prior_covariance, refine
from deepmp_edge.planning.surface import cap_tilt, level_y, smooth_normals, wedge_line

CFG = ProMPConfig.for_task("wpp")


def _smooth_weights(rng: np.random.Generator, cfg: ProMPConfig = CFG) -> np.ndarray:
    z = promp.phase(cfg.n_samples)
    q = np.column_stack([0.3 * np.sin(2 * np.pi * z * (j + 1) / 7 + j) for j in range(7)])
    return promp.trajectory_to_weights(q + rng.normal(0, 1e-3, 7), cfg)


def test_prior_covariance_is_positive_definite_even_from_a_rank_deficient_card():
    rng = np.random.default_rng(0)
    resid = rng.normal(0, 0.05, (5, CFG.n_weights))  # 5 test residuals: rank 5 of 70
    card = np.cov(resid, rowvar=False)
    assert np.linalg.matrix_rank(card) < CFG.n_weights
    cov = prior_covariance(card, CFG, floor_std=0.05, length=0.25)
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 1e-6
    # neighbouring basis functions of a joint correlate, other joints do not
    k = prior_covariance(None, CFG, 0.05, 0.25)
    assert k[0, 1] > 0.5 * k[0, 0] and k[0, CFG.n_basis] == 0.0


def test_conditioning_passes_through_the_via_points_and_leaves_the_rest_near_the_model():
    rng = np.random.default_rng(1)
    w = _smooth_weights(rng)
    q_model = promp.weights_to_trajectory(w, CFG)
    cov = prior_covariance(None, CFG, 0.05, 0.25)
    start = q_model[0] + 0.05
    goal = q_model[-1] - 0.08
    w1 = condition_on_via_points(w, cov, np.array([0.0, 1.0]), np.stack([start, goal]), 1e-5, CFG)
    q1 = promp.weights_to_trajectory(w1, CFG)
    np.testing.assert_allclose(q1[0], start, atol=1e-4)
    np.testing.assert_allclose(q1[-1], goal, atol=1e-4)
    mid = len(q1) // 2  # the correction spreads smoothly: in the middle it is smaller than at the ends
    assert np.max(np.abs(q1[mid] - q_model[mid])) < 0.08
    # no via-points moved nothing
    w0 = condition_on_via_points(w, cov, promp.phase(len(q_model))[[mid]], q_model[[mid]], 1e-5, CFG)
    np.testing.assert_allclose(promp.weights_to_trajectory(w0, CFG), q_model, atol=1e-4)


def test_refine_keeps_the_trajectory_and_lets_dense_via_points_hold():
    rng = np.random.default_rng(2)
    w = _smooth_weights(rng)
    cov = prior_covariance(None, CFG, 0.05, 0.25)
    mean_f, cov_f, fine = refine(w, cov, CFG, 20)
    assert fine.n_basis == 20 and cov_f.shape == (140, 140)
    np.testing.assert_allclose(promp.weights_to_trajectory(mean_f, fine), promp.weights_to_trajectory(w, CFG), atol=2e-3)
    # a wiggle of 24 via-points: the fine basis follows it far closer than the model's 10 functions
    idx = np.round(np.linspace(0, CFG.n_samples - 1, 24)).astype(int)
    z = promp.phase(CFG.n_samples)[idx]
    target = promp.weights_to_trajectory(w, CFG)[idx] + 0.02 * np.sin(6 * np.pi * z)[:, None]
    err = []
    for m, c, cfg in ((w, cov, CFG), (mean_f, cov_f + prior_covariance(None, fine, 0.05, 0.125), fine)):
        w1 = condition_on_via_points(m, c, z, target, 1e-4, cfg)
        err.append(np.max(np.abs(promp.weights_to_trajectory(w1, cfg)[idx] - target)))
    assert err[1] < 0.5 * err[0], err


def test_conditioning_step_records_what_it_moved():
    step = ConditioningStep("goal", 0.12, 0.034, "q(T)")
    d = step.to_dict()
    assert d == {"name": "goal", "joint_change_rad": 0.12, "contact_change_m": 0.034, "detail": "q(T)"}
    assert ConditioningStep("x", 0.0, float("nan")).to_dict()["contact_change_m"] is None


def test_wedge_line_runs_straight_from_start_to_end_with_the_models_bow_clipped():
    start, end = np.array([0.5, 0.0]), np.array([0.55, 0.0])
    u = np.linspace(0, 1, 11)
    model = np.column_stack([0.4 + 0.06 * u, 0.1 + 0.02 * np.sin(np.pi * u)])  # elsewhere, bowed by 20 mm
    xy, clipped = wedge_line(start, end, model, max_lateral=0.005)
    np.testing.assert_allclose(xy[0], start)
    np.testing.assert_allclose(xy[-1], end)
    assert np.max(np.abs(xy[:, 1])) == pytest.approx(0.005) and clipped == pytest.approx(0.015, abs=1e-3)
    assert np.all(np.diff(xy[:, 0]) > 0)


def test_normals_are_smoothed_capped_and_the_hand_kept_level():
    t = np.linspace(0, 1, 24)
    tilt = 0.9 * t + 0.05 * np.sin(40 * t)  # a kinked tilt profile up to ~52 degrees
    n = np.column_stack([np.sin(tilt), np.zeros_like(t), np.cos(tilt)])
    s = smooth_normals(n, first=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(s[0], [0, 0, 1], atol=1e-2)
    assert np.max(np.abs(np.diff(np.arccos(s[:, 2]), 2))) < np.max(np.abs(np.diff(tilt, 2)))
    c = cap_tilt(n, 0.7)
    assert np.all(np.arccos(np.clip(c[:, 2], -1, 1)) <= 0.7 + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0)
    y = level_y(np.array([1.0, 0.0]), np.array([0.0, -1.0, 0.3]))
    np.testing.assert_allclose(y, [0.0, -1.0, 0.0])
