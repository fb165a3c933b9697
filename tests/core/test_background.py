"""``core.background.Background``: one call on a thread of its own (the consistency check's wide
blur runs beside the rest of the check): its value or its failure reaches the caller, and no
thread is left behind."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deepmp_edge.core.background import Background


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name.startswith("deepmp-edge-background")}


def test_background_hands_back_values_and_failures():
    assert Background(np.add, 2, 3).result() == 5
    failing = Background(np.zeros, -1)  # negative dimensions: ValueError inside the thread
    failing.wait()
    with pytest.raises(ValueError):
        failing.result()
    started = threading.Event()

    def slow():
        started.set()
        return "done"

    work = Background(slow)
    assert started.wait(5) and work.result() == "done"
    assert not _threads()
