"""Shared pytest fixtures: tiny generated datasets, built once per test session.

``tiny_rtp_dir``  24 RTP-RGBD samples over regions A-D (13/6/3/2)
``tiny_wpp_dir``  28 WPP samples: every configuration I-IV x every path 1-7, one trial each
``tiny_rgb_dir``  8 RTP-RGB samples (phantom on a base plate, target its corner)

Each is a read-only directory in pytest's session temp folder (seed 0): copy it before
modifying anything.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TINY_RTP_SAMPLES = 24
TINY_WPP_SAMPLES = 28
TINY_RGB_SAMPLES = 8


@pytest.fixture(scope="session")
def tiny_rtp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from deepmp_edge.sim import generate

    return generate("rtp-rgbd", tmp_path_factory.mktemp("data") / "rtp-rgbd", seed=0, samples=TINY_RTP_SAMPLES)


@pytest.fixture(scope="session")
def tiny_wpp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from deepmp_edge.sim import generate

    return generate("wpp", tmp_path_factory.mktemp("data") / "wpp", seed=0, samples=TINY_WPP_SAMPLES)


@pytest.fixture(scope="session")
def tiny_rgb_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from deepmp_edge.sim import generate

    return generate("rtp-rgb", tmp_path_factory.mktemp("data") / "rtp-rgb", seed=0, samples=TINY_RGB_SAMPLES)
