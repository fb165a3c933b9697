"""Shared pytest fixtures: tiny generated datasets, built once per test session.

``tiny_rtp_dir``  24 RTP-RGBD samples over regions A-D (13/6/3/2)
``tiny_wpp_dir``  28 WPP samples: every configuration I-IV x every path 1-7, one trial each
``tiny_rgb_dir``  8 RTP-RGB samples (phantom on a base plate, target its corner)
``lab_zoo_key``   (autouse) a test lab's Ed25519 key: trusted through ``DEEPMP_EDGE_ZOO_KEY``, and
                  ``DEEPMP_EDGE_ZOO_SIGNING_KEY`` makes ``export`` sign the zoos tests build with it
``scene``         the synthetic dome on the table (:func:`helpers.dome_scene`), per module

The dataset directories are read-only, in pytest's session temp folder (seed 0): copy one before
modifying anything. Under pytest-xdist (``make test`` runs ``-n 2``) each worker is its own session;
the first worker to need a dataset generates it into the run's common temp folder under a file lock
and the others read that copy (generation is seeded, so it is the same files either way; each set
costs ~4-9 s of CPU). Shared plain helpers (the repository root, scene builders) are the module
``tests/helpers.py``, importable from every folder under ``tests/``.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import deepmp_edge  # noqa: F401  (before numpy: one BLAS thread, as the CLI runs)
import pytest

if os.environ.get("PYTEST_XDIST_WORKER") is not None:
    # pytest-xdist: each worker gets its share of the CPUs for torch's intra-op threads (training
    # code asks for 2 through TrainConfig / BuildOptions). Two workers on two cores with two torch
    # threads each oversubscribe: OpenMP's barriers then cost 2-8x the wall time of one thread
    # (measured: the autoencoder training of test_export_models, two copies at once, 24-63 s with
    # 2 threads vs 8-11 s with 1). Every worker collects the whole suite, so it imports torch
    # anyway (test_export_* at their top); importing it here costs nothing extra.
    _CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    _TORCH_CAP = max(1, _CPUS // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    try:
        import torch
    except ImportError:  # the runtime-only install: no training tests
        torch = None
    if torch is not None:
        _set_num_threads = torch.set_num_threads

        def _capped_set_num_threads(n: int) -> None:
            _set_num_threads(max(1, min(int(n), _TORCH_CAP)))

        torch.set_num_threads = _capped_set_num_threads
        _capped_set_num_threads(_TORCH_CAP)

TINY_RTP_SAMPLES = 24
TINY_WPP_SAMPLES = 28
TINY_RGB_SAMPLES = 8


def _generated(tmp_path_factory: pytest.TempPathFactory, kind: str, samples: int) -> Path:
    """``generate(kind, ..., seed=0, samples=samples)``, once per test run (see the module docstring)."""
    from deepmp_edge.sim import generate

    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # a plain (one-process) run
        return generate(kind, tmp_path_factory.mktemp("data") / kind, seed=0, samples=samples)
    shared = tmp_path_factory.getbasetemp().parent / "shared-data"  # common to this run's workers
    shared.mkdir(exist_ok=True)
    out, done = shared / kind, shared / f"{kind}.done"
    with open(shared / f"{kind}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.is_file():
            generate(kind, out, seed=0, samples=samples, overwrite=True)  # a crashed worker's part
            done.touch()
    return out


@pytest.fixture(scope="session")
def tiny_rtp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generated(tmp_path_factory, "rtp-rgbd", TINY_RTP_SAMPLES)


@pytest.fixture(scope="session")
def tiny_wpp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generated(tmp_path_factory, "wpp", TINY_WPP_SAMPLES)


@pytest.fixture(scope="session")
def tiny_rgb_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generated(tmp_path_factory, "rtp-rgb", TINY_RGB_SAMPLES)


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
