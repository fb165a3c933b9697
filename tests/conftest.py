"""Shared pytest fixtures: tiny generated datasets, built once per test session.

``tiny_rtp_dir``  24 RTP-RGBD samples over regions A-D (13/6/3/2)
``tiny_wpp_dir``  28 WPP samples: every configuration I-IV x every path 1-7, one trial each
``tiny_rgb_dir``  8 RTP-RGB samples (phantom on a base plate, target its corner)
``lab_zoo_key``   (autouse) a test lab's Ed25519 key: trusted through ``DEEPMP_EDGE_ZOO_KEY``, and
                  ``DEEPMP_EDGE_ZOO_SIGNING_KEY`` makes ``export`` sign the zoos tests build with it
``scene``         the synthetic dome on the table (:func:`helpers.dome_scene`), per module

The dataset directories are read-only, in pytest's session temp folder (seed 0): copy one before
modifying anything. Shared plain helpers (the repository root, scene builders) are the module
``tests/helpers.py``, importable from every folder under ``tests/``.
"""

from __future__ import annotations

from pathlib import Path

import deepmp_edge  # noqa: F401  (before numpy: one BLAS thread, as the CLI runs)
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


@pytest.fixture(scope="session", autouse=True)
def lab_zoo_key(tmp_path_factory: pytest.TempPathFactory):
    """Private-key path of a test lab's zoo key (trusted, and used by export to sign; see above)."""
    from deepmp_edge.io.signing import SIGNING_KEY_ENV, ZOO_KEY_ENV, generate_key

    key, pub = generate_key(tmp_path_factory.mktemp("keys") / "lab_zoo_key")
    mp = pytest.MonkeyPatch()
    mp.setenv(ZOO_KEY_ENV, str(pub))
    mp.setenv(SIGNING_KEY_ENV, str(key))
    yield key
    mp.undo()


@pytest.fixture(scope="module")
def scene():
    """The synthetic dome on the table at z = 0 (:func:`helpers.dome_scene`); a module may define its own."""
    from helpers import dome_scene

    return dome_scene()
