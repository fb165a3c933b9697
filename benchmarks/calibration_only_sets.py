"""Issue 11 diagnosis: RTP-RGBD sets of the TRAINING domain with only the shift domain's systematic
camera calibration error (1.5-3 deg, 5-10 mm; one draw per set, seeded by the set's seed), so the
refusal chain and the models can be judged on the calibration error alone
(``python benchmarks/shift_chain.py OUT/c<seed> ...``).

Usage: ``python benchmarks/calibration_only_sets.py OUT SEED [SEED ...]`` (30 scenes per seed).
It registers a third domain 'calib' in this process only (a generator code of 7 keeps its random
streams apart from the train and shift domains'); sim/ is not changed.
"""
import sys
from dataclasses import replace
from deepmp_edge.sim import domain as dm
from deepmp_edge.sim.generate import generate
dm.DOMAINS["calib"] = replace(dm.DOMAINS["train"], name="calib", calib_rot_deg=((1.5, 3.0),), calib_trans=((0.005, 0.010),))
import sys as _s; gm = _s.modules["deepmp_edge.sim.generate"]
gm._DOMAIN_CODE["calib"] = 7
for seed in sys.argv[2:]:
    generate("rtp-rgbd", f"{sys.argv[1]}/c{seed}/rtp-rgbd", seed=int(seed), samples=30, workers=1, domain="calib")
    print(seed, flush=True)
