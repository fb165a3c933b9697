"""Where the contact-speed cap steps down (free -> approach speed), the retimed 1 kHz plan stays
under the interpolated cap on its first attempt."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import SafetyReport
from deepmp_edge.safety.retime import retime

RTP = promp.ProMPConfig.for_task("rtp")
LIM = load_panda().limits


def _line(delta: np.ndarray) -> np.ndarray:
    """Weights of the straight joint path HOME -> HOME + delta (a fast-moving contact point)."""
    u = np.linspace(0.0, 1.0, RTP.n_samples)[:, None]
    return promp.trajectory_to_weights(HOME + u * delta, RTP)


@pytest.mark.parametrize("seed", range(6))
def test_a_cap_step_inside_the_path_holds_on_the_first_attempt(seed):
    rng = np.random.default_rng(seed)
    delta = rng.uniform(-0.6, 0.6, 7)
    w = _line(delta)
    cfg = SafetyConfig.load().with_(retime_attempts=1)
    phases = np.linspace(0.0, 1.0, 301)
    step = rng.uniform(0.3, 0.7)
    gap = np.where(phases < step, 0.2, 0.01)  # far from the phantom, then within approach_distance
    rep = SafetyReport("rtp", cfg.to_dict())
    timed = retime(w, RTP, phases, gap, cfg, rep, LIM)
    assert rep.check("retime.contact_speed_ratio").value <= 1.0
    assert timed.attempts == 1 and rep.check("retime.duration").passed
    # (before each gridpoint took its neighbours' lower cap, seeds 3 and 4 were refused: the
    # time law bulged 0.8 % and 10 % above the interpolated cap inside the step)
