"""Where the contact-speed cap steps down (free -> approach speed), the retimed 1 kHz plan stays
under the interpolated cap: the attempt after a violation holds the step's lower cap at both ends
of the grid step that broke it, and a plan that held on its first attempt is not slowed."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety.config import SafetyConfig
from deepmp_edge.safety.report import RetimingRefusal, SafetyReport
from deepmp_edge.safety.retime import retime

RTP = promp.ProMPConfig.for_task("rtp")
LIM = load_panda().limits


def _case(seed: int):
    """A straight joint line from HOME (weights), the check phases and the finger's gap there:
    far from the phantom up to a random phase, then within approach_distance."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.2, 1.0)
    u = np.linspace(0.0, 1.0, RTP.n_samples)[:, None]
    w = promp.trajectory_to_weights(HOME + u * rng.uniform(-amp, amp, 7), RTP)
    phases = np.linspace(0.0, 1.0, 301)
    return w, phases, np.where(phases < rng.uniform(0.2, 0.8), 0.2, 0.01)


# 27, 42 and 192 were refused when a violation only scaled every cap (the contact speed stayed
# 0.1-1.5 % over the cap after three attempts)
@pytest.mark.parametrize("seed", [0, 3, 27, 42, 192])
def test_a_cap_step_inside_the_path_is_held(seed):
    w, phases, gap = _case(seed)
    cfg = SafetyConfig.load()
    rep = SafetyReport("rtp", cfg.to_dict())
    timed = retime(w, RTP, phases, gap, cfg, rep, LIM)
    assert rep.check("retime.contact_speed_ratio").value <= 1.0 and rep.check("retime.duration").passed
    one = cfg.with_(retime_attempts=1)
    try:
        first = retime(w, RTP, phases, gap, one, SafetyReport("rtp", one.to_dict()), LIM)
    except RetimingRefusal as exc:  # the step broke the cap on the first attempt: a later one held it
        assert "contact_speed" in str(exc) and timed.attempts >= 2
    else:  # held at once: the same plan as with more attempts allowed (nothing lowered, not slowed)
        assert timed.attempts == 1 and np.array_equal(first.q, timed.q)
