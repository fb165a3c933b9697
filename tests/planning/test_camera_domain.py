"""The raw networks' camera domain (issue 11): the bound follows the training domain, and a raw plan
from a camera tilted or offset beyond it is refused while a conditioned plan is corrected."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepmp_edge.planning.camera_domain import (
    OFFSET_ERROR_SD,
    TILT_ERROR_SD_DEG,
    TRAIN_JITTER_ROT_DEG,
    TRAIN_JITTER_TRANS,
    TRAINING_CAMERA,
    CameraDomain,
    CameraOutOfDomain,
    camera_domain_reason,
    check_camera_domain,
)
from deepmp_edge.planning.values import OutOfDistribution


def test_the_constants_are_the_training_domains_camera_jitter():
    from deepmp_edge.sim.domain import DOMAINS

    dom = DOMAINS["train"]
    assert TRAIN_JITTER_ROT_DEG == dom.jitter_rot_deg and TRAIN_JITTER_TRANS == dom.jitter_trans
    assert dom.training_range("calib_rot_deg") == (0.0, 0.0) and dom.training_range("calib_trans") == (0.0, 0.0)
    # the shift domain's calibration error starts beyond the bound the training domain gives
    assert math.radians(DOMAINS["shift"].training_range("calib_rot_deg")[0]) > TRAINING_CAMERA.max_tilt


def test_the_bound_refuses_the_stated_share_of_simulated_training_cameras():
    """Draw cameras as the training domain does (jitter per axis + the measurement's error): the share
    beyond a bound derived for 2 % per frame is 2 % (binomial, 5 sd), half tilt, half offset."""
    rng = np.random.default_rng(95301)
    dom = CameraDomain.from_ranges(TRAIN_JITTER_ROT_DEG, TRAIN_JITTER_TRANS, false_refusal=0.02)
    n = 200_000
    s_t = math.radians(math.hypot(TRAIN_JITTER_ROT_DEG, TILT_ERROR_SD_DEG))
    tilt = np.linalg.norm(rng.normal(0.0, s_t, (n, 2)), axis=1)  # the two components across the table normal
    off = rng.normal(0.0, math.hypot(TRAIN_JITTER_TRANS, OFFSET_ERROR_SD), n)
    out_t, out_o = tilt > dom.max_tilt, np.abs(off) > dom.max_offset
    for share, want in ((out_t.mean(), 0.01), (out_o.mean(), 0.01), ((out_t | out_o).mean(), 0.02 - 1e-4)):
        assert abs(share - want) < 5 * math.sqrt(want * (1 - want) / n), (share, want)
    # the default: 1e-4 per frame, 0.89 deg / 4.1 mm
    assert math.degrees(TRAINING_CAMERA.max_tilt) == pytest.approx(0.8945, abs=1e-3)
    assert 1000 * TRAINING_CAMERA.max_offset == pytest.approx(4.061, abs=1e-3)


def test_a_calibration_range_moves_the_bound_by_its_edge():
    base = CameraDomain.from_ranges(0.2, 0.001)
    wide = CameraDomain.from_ranges(0.2, 0.001, calib_rot_deg=1.0, calib_trans=0.005)
    assert wide.max_tilt - base.max_tilt == pytest.approx(math.radians(1.0))
    assert wide.max_offset - base.max_offset == pytest.approx(0.005)
    assert CameraDomain.from_ranges(0.2, 0.001, false_refusal=1e-6).max_tilt > base.max_tilt
    with pytest.raises(ValueError, match="false_refusal"):
        CameraDomain.from_ranges(0.2, 0.001, false_refusal=0.0)
    with pytest.raises(ValueError, match="bounds"):
        CameraDomain(max_tilt=0.0, max_offset=0.004)


def test_the_reason_names_what_is_outside_in_one_line():
    t, o = TRAINING_CAMERA.max_tilt, TRAINING_CAMERA.max_offset
    assert camera_domain_reason(0.0, 0.0) is None
    assert camera_domain_reason(0.999 * t, -0.999 * o) is None
    for tilt, off in ((1.01 * t, 0.0), (0.0, 1.01 * o), (0.0, -1.01 * o), (float("nan"), 0.0)):
        why = camera_domain_reason(tilt, off)
        assert why is not None and why.startswith("camera domain:") and "\n" not in why
    assert "1.50 deg" in camera_domain_reason(math.radians(1.5), 0.0)
    assert "-8.0 mm" in camera_domain_reason(0.0, -0.008)


def test_check_raises_a_refusal_naming_the_model():
    class Cam:
        tilt, offset = math.radians(1.2), 0.0

    with pytest.raises(CameraOutOfDomain, match="out of distribution for cnn-rtp: camera domain") as exc:
        check_camera_domain(Cam(), "cnn-rtp")
    assert isinstance(exc.value, OutOfDistribution) and exc.value.exit_code == 3
    with pytest.raises(CameraOutOfDomain):
        check_camera_domain(None, "cnn-rtp")  # no measurement
    Cam.tilt = math.radians(0.3)
    check_camera_domain(Cam(), "cnn-rtp")


def _frame(seed: int, calibration=None):
    from deepmp_edge.core.camera import camera_extrinsics
    from deepmp_edge.sim.domain import DOMAINS
    from deepmp_edge.sim.placement import rtp_scene
    from deepmp_edge.sim.render import render

    rng = np.random.default_rng([seed, 0])
    sc = rtp_scene(rng, "A", DOMAINS["train"], camera_extrinsics(), calibration)
    fr = render(sc.phantom, rng, extrinsics=sc.true_extrinsics, clutter=list(sc.distractors), style=sc.style)
    return fr.rgb, fr.depth


def test_a_raw_plan_from_a_tilted_camera_is_refused_and_a_conditioned_one_is_not():
    """A training scene whose camera is 1.5 deg off its calibration: the planner measures and corrects
    the tilt (perceive accepts, the conditioned plan is made), but the raw network would read a
    tilted image, so the raw plan is refused. The same scene family without the error plans raw."""
    from deepmp_edge.planning.planner import Planner

    planner = Planner(threads=1)
    rgb, depth = _frame(95202, (np.radians([1.5, 0.0, 0.0]), np.zeros(3)))
    per = planner.perceive(planner.frame(rgb, depth))
    assert 1.2 < math.degrees(per.camera.tilt) < 1.8
    with pytest.raises(CameraOutOfDomain, match="camera domain: the table is 1.[3-6]"):
        planner.plan(rgb, depth, "rtp", conditioning=False, perception=per)
    assert planner.plan(rgb, depth, "rtp", perception=per).conditioning  # conditioned: corrected, planned
    rgb, depth = _frame(95201)
    per = planner.perceive(planner.frame(rgb, depth))
    assert math.degrees(per.camera.tilt) < 0.5
    assert planner.plan(rgb, depth, "rtp", conditioning=False, perception=per).conditioning == []
