"""bench accuracy's OOD side: the Wilson interval of refusal shares and the frame gate's scoring of shared frames."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.bench.ood import gate_scores, non_phantom_frames
from deepmp_edge.bench.stats import proportion_ci


def test_wilson_interval_matches_the_closed_form_and_is_sensible_at_zero():
    z = proportion_ci(0, 82)
    assert z["share"] == 0.0 and z["lo"] == 0.0
    assert z["hi"] == pytest.approx(1.959964 ** 2 / (82 + 1.959964 ** 2), rel=1e-9)  # k = 0: z^2 / (n + z^2)
    h = proportion_ci(2, 400)
    assert h["lo"] < 0.005 < h["hi"] and 0.001 < h["lo"] and h["hi"] < 0.02
    assert proportion_ci(0, 0)["share"] is None
    with pytest.raises(ValueError):
        proportion_ci(5, 4)


def test_gate_scores_score_each_distinct_frame_once():
    calls = []

    class Gate:
        def score(self, r, d):
            calls.append(1)
            return float(r.sum())

    a, b = np.ones((2, 2, 3)), np.full((2, 2, 3), 2.0)
    da, db = np.ones((2, 2)), np.ones((2, 2))
    per, uniq = gate_scores(Gate(), [a, a, b, None], [da, da, db, None])
    assert len(calls) == 2 and sorted(uniq.tolist()) == [12.0, 24.0]
    assert per[:3].tolist() == [12.0, 12.0, 24.0] and np.isnan(per[3])


def test_non_phantom_frames_are_rgbd_pairs_and_the_look_is_checked():
    fr = non_phantom_frames(1, 3, "plain")
    assert set(fr) == {"table only", "a box", "hand-like blob"}
    rgb, depth = fr["a box"][0]
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8 and depth.shape == (480, 640)
    with pytest.raises(ValueError, match="look"):
        non_phantom_frames(1, 3, "studio")
