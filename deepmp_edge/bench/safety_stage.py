"""Benchmark of the motion-safety stage: one 150-sample RTP trajectory, one core.

Prints p50/p90/p99 of ``make_safe`` end to end (wall and CPU time: on a shared machine the CPU
time is the steadier figure) and each stage's share (durations recorded in the report), plus
the projection QP when it has work to do, and stage 3 with its sphere tier beside the previous
box filter (calls alternated). Speed is printed, never asserted.

    taskset -c 0 .venv/bin/python python -m deepmp_edge.bench.safety_stage [--runs 50]
"""

from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS thread pool

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach  # noqa: E402

from deepmp_edge.core import promp  # noqa: E402
from deepmp_edge.core.robot import HOME, load_panda  # noqa: E402
from deepmp_edge.safety import SafetyConfig, Scene, make_safe  # noqa: E402
from deepmp_edge.safety.collision import check_collisions  # noqa: E402
from deepmp_edge.safety.report import SafetyReport  # noqa: E402


def _pct(x, q):
    return float(np.percentile(np.asarray(x), q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cfg = promp.ProMPConfig.for_task("rtp")
    v, f = dome_mesh()
    scene = Scene(0.0, v, f)
    safety = SafetyConfig.load()
    lim = load_panda().limits
    cases = {"feasible reach": reach(contact_pose(0.002))}
    q = reach(contact_pose(0.002)).copy()
    q[:, 6] += (lim.upper[6] + 0.02 - q[75, 6]) * np.sin(np.pi * promp.phase(150)) ** 2
    cases["reach past joint-7 limit (QP)"] = q
    for name, traj in cases.items():
        make_safe(traj, HOME, scene, "rtp", safety, cfg)  # warm-up: imports, caches, solver
        totals, cpu, stages = [], [], {}
        for _ in range(args.runs):
            t0, c0 = time.perf_counter(), time.process_time()
            plan = make_safe(traj, HOME, scene, "rtp", safety, cfg)
            totals.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
            for k, d in plan.report.durations.items():
                stages.setdefault(k, []).append(d)
        total50 = _pct(totals, 50)
        print(f"{name}: {len(plan.t)} samples at 1 kHz ({plan.duration:.2f} s), "
              f"{int(plan.report.check('collision.check_poses').value)} collision poses, {args.runs} runs, 1 core")
        print(f"  make_safe    p50 {total50:7.2f} ms   p90 {_pct(totals, 90):7.2f} ms   p99 {_pct(totals, 99):7.2f} ms   "
              f"(target <= 10 ms p50, issue 12)")
        print(f"  make_safe    CPU p50 {_pct(cpu, 50):7.2f} ms   p90 {_pct(cpu, 90):7.2f} ms")
        for k, d in stages.items():
            print(f"  {k:<12} p50 {_pct(d, 50):7.2f} ms   p90 {_pct(d, 90):7.2f} ms   share {100 * _pct(d, 50) / total50:5.1f}%")
        new, old = [], []
        for _ in range(max(5, args.runs // 2)):
            for tiers, out in (("spheres", new), ("boxes", old)):
                c0 = time.process_time()
                check_collisions(plan.weights, cfg, scene, "rtp", safety, SafetyReport("rtp", safety.to_dict()), tiers=tiers)
                out.append((time.process_time() - c0) * 1e3)
        print(f"  stage 3 CPU: sphere tier p50 {_pct(new, 50):7.2f} ms (p90 {_pct(new, 90):.2f})   previous box filter "
              f"p50 {_pct(old, 50):7.2f} ms (p90 {_pct(old, 90):.2f})   {_pct(old, 50) / _pct(new, 50):.1f}x")


if __name__ == "__main__":
    main()
