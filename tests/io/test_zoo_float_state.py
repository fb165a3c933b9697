"""Running a zoo model leaves the process's floating-point state alone (no flush-to-zero leak)."""

from __future__ import annotations

import numpy as np

from deepmp_edge.io.zoo import ZOO_DIR, load_model

SUBNORMAL = 5e-324  # the smallest positive double


def test_subnormals_survive_a_model_run():
    zm = load_model("cnn_residual-rtp", ZOO_DIR, threads=1)
    feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)
             for i in zm.session.get_inputs()}
    zm.run(**feeds)
    # onnxruntime's set_denormal_as_zero would leave the calling thread's FTZ/DAZ bits set:
    # every later float operation of the process would read subnormals as zero
    assert np.float64(SUBNORMAL) * 1.0 == SUBNORMAL
    assert (np.array([2.2250738585072014e-308]) / 4.0)[0] > 0.0
