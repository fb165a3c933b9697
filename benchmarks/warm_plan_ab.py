"""Issue 12 (P, session of 2026-12-17): warm ``Planner.perceive`` and ``Planner.plan`` (RTP, WPP path 1)
of this tree against the same tree with P's files put back as they were (a renamed copy, so the
other engineers' uncommitted work is in both), calls alternated in one process: per measure the
median new and old and the median ratio new/old with a bootstrap 95 % CI; wall, process CPU and
the main thread's CPU (the critical path where a core is free: the consistency check's wide blur
runs on a thread of its own).

Recipe::

    mkdir -p /tmp/P/old2/deepmp_edge_old && cp -r deepmp_edge/* /tmp/P/old2/deepmp_edge_old/
    cp -r safety zoo export /tmp/P/old2/deepmp_edge_old/
    for f in <P's files>; do git show <commit>:$f > /tmp/P/old2/deepmp_edge_old/${f#deepmp_edge/}; done
    grep -rl deepmp_edge --include=*.py /tmp/P/old2 | xargs sed -i 's/\\bdeepmp_edge\\b/deepmp_edge_old/g'
    OLD=/tmp/P/old2 NFRESH=3 python benchmarks/warm_plan_ab.py [PAIRS]
"""
import sys, time, os
sys.path.insert(0, os.environ.get("OLD", "/tmp/P/old2"))
import deepmp_edge
import numpy as np
import deepmp_edge.planning.planner as NPl, deepmp_edge_old.planning.planner as OPl
from deepmp_edge.bench.plan_latency import demo_frame
from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.sim.domain import DOMAINS, dataset_calibration
reps = int(sys.argv[1]) if len(sys.argv) > 1 else 6
frames = [demo_frame()]
seed = 71001; rng = np.random.default_rng(seed); calib = dataset_calibration(seed, DOMAINS["train"])
for i in range(int(os.environ.get("NFRESH", 3))):
    _, rgb, d = draw_task_scene(rng, "train", False, calib); frames.append((rgb, d))
npl, opl = NPl.Planner(threads=1), OPl.Planner(threads=1)
res, loads = {}, [os.getloadavg()[0]]
for fi, (rgb, d) in enumerate(frames):
    frn, fro = npl.frame(rgb, d), opl.frame(rgb, d)
    tests = {"Planner.perceive": (lambda: npl.perceive(frn), lambda: opl.perceive(fro)),
             "Planner.plan rtp": (lambda: npl.plan(rgb, d, "rtp"), lambda: opl.plan(rgb, d, "rtp")),
             "Planner.plan wpp path 1": (lambda: npl.plan(rgb, d, "wpp", path=1), lambda: opl.plan(rgb, d, "wpp", path=1))}
    for st, (fa, fb) in tests.items():
        try: fa(); fb()
        except Exception as exc:
            print("skip", fi, st, type(exc).__name__); continue
        for r in range(reps):
            w, c = {}, {}
            for nm, f in ((("n", fa), ("o", fb)) if r % 2 == 0 else (("o", fb), ("n", fa))):
                t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time(); f()
                w[nm], c[nm] = (time.perf_counter() - t0, time.process_time() - c0, time.thread_time() - m0), None
            res.setdefault(st, []).append((w["n"], w["o"]))
    loads.append(os.getloadavg()[0])
boot = np.random.default_rng(0)
print(f"{len(frames)} frames (demo + {len(frames)-1} fresh, seed {seed}), {reps} alternated pairs each; load {min(loads):.1f}-{max(loads):.1f}")
for st, v in res.items():
    v = np.array(v)  # (n, 2 [new, old], 3 [wall, cpu, main])
    for j, lab in enumerate(("wall", "process CPU", "main-thread CPU")):
        r = v[:, 0, j] / v[:, 1, j]
        bs = [np.median(r[boot.integers(0, len(r), len(r))]) for _ in range(2000)]
        print(f"{st:24s} {lab:16s} new {1e3*np.median(v[:,0,j]):7.1f} ms old {1e3*np.median(v[:,1,j]):7.1f} ms ratio {np.median(r):.3f} [{np.percentile(bs,2.5):.3f}, {np.percentile(bs,97.5):.3f}] n={len(r)}")
