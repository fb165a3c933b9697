"""Stage 5's retry rule: a 1 kHz violation lowers only the exceeded limit's own scale, by 0.95 / ratio,
at most halving it (the first design halved every scale and doubled a plan's duration)."""

from __future__ import annotations

import pytest

from deepmp_edge.safety.retime import _rescaled

OK = {"velocity": 0.5, "acceleration": 0.5, "jerk": 0.1, "contact_speed": 0.9}


def test_a_contact_speed_overshoot_lowers_only_the_contact_cap_factor():
    v, a, f, w = _rescaled(OK | {"contact_speed": 1.3}, 0.5, 0.5, 0.8, 0.015)
    assert (v, a, w) == (0.5, 0.5, 0.015)
    assert f == pytest.approx(0.8 * 0.95 / 1.3)


def test_a_joint_limit_overshoot_lowers_velocity_and_acceleration_together():
    v, a, f, w = _rescaled(OK | {"acceleration": 1.05}, 0.5, 0.5, 0.8, 0.015)
    assert v == pytest.approx(0.5 * 0.95 / 1.05) and a == pytest.approx(0.5 * 0.95 / 1.05)
    assert (f, w) == (0.8, 0.015)


def test_jerk_doubles_the_filter_window_only():
    assert _rescaled(OK | {"jerk": 1.2}, 0.5, 0.5, 0.8, 0.015) == (0.5, 0.5, 0.8, 0.03)


def test_a_large_overshoot_at_most_halves_and_nothing_changes_without_one():
    v, a, f, w = _rescaled(OK | {"contact_speed": 3.0, "velocity": 2.5}, 0.5, 0.5, 0.8, 0.015)
    assert (v, a, f) == (0.25, 0.25, 0.4) and w == 0.015
    assert _rescaled(OK, 0.5, 0.5, 0.8, 0.015) == (0.5, 0.5, 0.8, 0.015)
