"""Issue 11: RTP-RGBD sets of the SHIFT domain without its systematic camera calibration error (the
camera as calibrated, with the training domain's per-frame jitter), so the refusal chain and the
raw networks can be judged on the other shifted parameters alone (phantom shape and look, lens
distortion, depth artefacts, distractors, shadows): ``python benchmarks/shift_chain.py OUT/n<seed> ...``.
The complement of ``benchmarks/calibration_only_sets.py``.

Usage: ``python benchmarks/shift_without_calibration_sets.py OUT SEED [SEED ...]`` (40 scenes per seed).
It registers a domain 'shift-nocalib' in this process only (generator code 8 keeps its random
streams apart from the others'); sim/ is not changed.
"""
import sys
from dataclasses import replace

from deepmp_edge.sim import domain as dm
from deepmp_edge.sim.generate import generate

dm.DOMAINS["shift-nocalib"] = replace(dm.DOMAINS["shift"], name="shift-nocalib", calib_rot_deg=((0.0, 0.0),),
                                      calib_trans=((0.0, 0.0),))
gm = sys.modules["deepmp_edge.sim.generate"]
gm._DOMAIN_CODE["shift-nocalib"] = 8
for seed in sys.argv[2:]:
    generate("rtp-rgbd", f"{sys.argv[1]}/n{seed}/rtp-rgbd", seed=int(seed), samples=40, workers=1, domain="shift-nocalib")
    print(seed, flush=True)
