"""Issue 12: A/B timing of the perception stages, the old code (a renamed snapshot, deepmp_edge_old:
see benchmarks/perception_parity.py for the recipe) against this tree, calls alternated in one
process; per stage the median new and old time and the median ratio with a bootstrap 95 % CI.
usage: OLD=/tmp/p/old SEED=94001 python benchmarks/perception_ab.py [pairs per frame]"""
import sys, time, os
from dataclasses import replace
sys.path.insert(0, os.environ.get("OLD", "/tmp/p/old"))
import deepmp_edge  # before numpy: one OpenBLAS thread
import numpy as np
import deepmp_edge.planning.planner as NPl, deepmp_edge_old.planning.planner as OPl
import deepmp_edge.safety.scene as NS, deepmp_edge_old.safety.scene as OS
import deepmp_edge.planning.perception as NP, deepmp_edge_old.planning.perception as OP
import deepmp_edge.planning.consistency as NC, deepmp_edge_old.planning.consistency as OC
from deepmp_edge.bench.plan_latency import demo_frame
from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.sim.domain import DOMAINS, dataset_calibration
reps = int(sys.argv[1]) if len(sys.argv) > 1 else 8
frames = [("demo",) + demo_frame()]
seed = int(os.environ.get("SEED", 94001)); rng = np.random.default_rng(seed); calib = dataset_calibration(seed, DOMAINS["train"])
for i in range(5):
    _, rgb, d = draw_task_scene(rng, "train", False, calib); frames.append((f"{seed}-{i}", rgb, d))
npl, opl = NPl.Planner(threads=1), OPl.Planner(threads=1)
def stages(P, S, C, pl, mod):
    def mk(fr):
        cam = S.level_camera(fr.depth, fr.intrinsics, fr.extrinsics); e = cam.extrinsics
        a = (fr.depth, fr.intrinsics, e)
        return {"level_camera": lambda: S.level_camera(fr.depth, fr.intrinsics, fr.extrinsics),
                "check_phantom": lambda: P.check_phantom(*a, config=pl.config),
                "consistency": lambda: C.check_frame_consistency(fr.image, *a, config=pl.config.consistency),
                "scene_from_depth": lambda: S.scene_from_depth(*a, replace(pl.config.scene, level=False)),
                "scene_from_depth (levelling too)": lambda: S.scene_from_depth(fr.depth, fr.intrinsics, fr.extrinsics, pl.config.scene),
                "depth_heights": lambda: P.depth_heights(*a),
                "detect_nipple": lambda: P.detect_nipple(fr.image, *a),
                "estimate_yaw": lambda: P.estimate_yaw(*a),
                "frame_gate": lambda: pl.frame_gate().parts(fr.image, fr.depth),
                "Planner.perceive": lambda: pl.perceive(fr, "rtp")}
    return mk
mk_new, mk_old = stages(NP, NS, NC, npl, NPl), stages(OP, OS, OC, opl, OPl)
res = {}
loads = [os.getloadavg()[0]]
for name, rgb, d in frames:
    fn, fo = mk_new(npl.frame(rgb, d)), mk_old(opl.frame(rgb, d))
    for st in fn:
        fn[st](); fo[st]()
        for r in range(reps):
            pair = []
            for f in ((fn, fo) if r % 2 == 0 else (fo, fn)):
                t0 = time.perf_counter(); f[st](); pair.append(time.perf_counter() - t0)
            tn, to = pair if r % 2 == 0 else pair[::-1]
            res.setdefault(st, []).append((tn, to))
    loads.append(os.getloadavg()[0])
boot = np.random.default_rng(0)
print(f"{len(frames)} frames (demo + 5 fresh, seed {seed}), {reps} alternated pairs per frame and stage; load avg 1-min {min(loads):.1f}-{max(loads):.1f}")
for st, v in res.items():
    v = np.array(v); r = v[:, 0] / v[:, 1]
    bs = [np.median(r[boot.integers(0, len(r), len(r))]) for _ in range(2000)]
    print(f"{st:32s} new {1e3*np.median(v[:,0]):7.2f} ms  old {1e3*np.median(v[:,1]):7.2f} ms  ratio {np.median(r):.3f} [{np.percentile(bs,2.5):.3f}, {np.percentile(bs,97.5):.3f}]")
