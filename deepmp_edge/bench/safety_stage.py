"""Benchmark of the motion-safety stage: one 150-sample RTP trajectory, one core.

Prints p50/p90/p99 of ``make_safe`` end to end (wall and CPU time: on a shared machine the CPU
time is the steadier figure) and each stage's share (durations recorded in the report), plus
the projection QP when it has work to do, and stage 3 with its sphere tier beside the previous
box filter and stages 4-5 with our numpy TOPP-RA beside toppra (calls alternated). Speed is
printed, never asserted.

``--exam`` adds the product's case: a warm examination of the demo scene (the reach, seven
wedges and the transfers between them) is planned once with every ``make_safe`` call recorded,
then those calls are replayed ``--exam-runs`` times: CPU per exam of the safety stage and of
each stage (p50 and range), stages 4-5 with toppra (alternated replays), and the warm exam's own
CPU beside it.

    taskset -c 0 .venv/bin/python -m deepmp_edge.bench.safety_stage [--runs 50] [--exam]
"""

from __future__ import annotations

import argparse
import contextlib
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS thread pool

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach  # noqa: E402

from deepmp_edge.core import promp  # noqa: E402
from deepmp_edge.core.robot import HOME, load_panda  # noqa: E402
from deepmp_edge.safety import SafetyConfig, Scene, make_safe  # noqa: E402
from deepmp_edge.safety.collision import check_collisions  # noqa: E402
from deepmp_edge.safety.report import SafetyReport  # noqa: E402
from deepmp_edge.safety.retime import RetimeStage, _run_retime  # noqa: E402
import deepmp_edge.safety as safety  # noqa: E402
import deepmp_edge.safety.pipeline as pipeline  # noqa: E402
from deepmp_edge.core.errors import Refusal  # noqa: E402
from deepmp_edge.io.inputs import read_depth, read_image  # noqa: E402
from deepmp_edge.planning.exam import plan_exam  # noqa: E402
from deepmp_edge.planning.planner import Planner  # noqa: E402
from deepmp_edge.sim.demonstrations import RTP_REGIONS  # noqa: E402
from deepmp_edge.sim.phantom import Phantom  # noqa: E402
from deepmp_edge.sim.render import render_scene  # noqa: E402


def _pct(x, q):
    return float(np.percentile(np.asarray(x), q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--exam", action="store_true", help="also replay a warm exam's make_safe calls")
    ap.add_argument("--exam-runs", type=int, default=5)
    ap.add_argument("--exam-seed", type=int, default=7, help="demo scene seed (deepmp-edge demo's default)")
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
        col = check_collisions(plan.weights, cfg, scene, "rtp", safety, SafetyReport("rtp", safety.to_dict()))
        new, old = [], []
        for _ in range(max(5, args.runs // 2)):
            for reference, out in ((False, new), (True, old)):
                c0 = time.process_time()
                _run_retime(plan.weights, cfg, col.phases, col.contact_gap, safety, lim, col.poses, reference=reference)
                out.append((time.process_time() - c0) * 1e3)
        print(f"  stages 4-5 CPU: numpy TOPP-RA p50 {_pct(new, 50):7.2f} ms (p90 {_pct(new, 90):.2f})   toppra "
              f"p50 {_pct(old, 50):7.2f} ms (p90 {_pct(old, 90):.2f})   {_pct(old, 50) / _pct(new, 50):.1f}x")


    if args.exam:
        exam_replay(args.exam_seed, args.exam_runs)


class _ToppraRetime(RetimeStage):
    """Stages 4-5 with toppra itself (the implementation :mod:`deepmp_edge.safety.topp` replaced)."""

    def run(self, draft):
        col = draft.collision
        return _run_retime(draft.projection.weights, draft.promp_config, col.phases, col.contact_gap, draft.config,
                           draft.limits, col.poses, reference=True)


@contextlib.contextmanager
def recorded_make_safe():
    """Every ``safety.make_safe`` call made inside the block (the planner calls it through the
    package), appended to the list it yields as (args, kwargs, outcome): 'accepted' or the
    refusal's class name; the real function is put back on exit."""
    calls, real = [], safety.make_safe

    def record(*a, **k):
        try:
            out = real(*a, **k)
        except Refusal as exc:
            calls.append((a, k, type(exc).__name__))
            raise
        calls.append((a, k, "accepted"))
        return out

    safety.make_safe = record
    try:
        yield calls
    finally:
        safety.make_safe = real


def _exam_calls(seed: int) -> tuple[list, list]:
    """The make_safe calls (args, kwargs, outcome) of one warm exam of the demo scene, and the
    warm exam's CPU seconds over three plans."""

    rng = np.random.default_rng(seed)  # the demo's scene (deepmp_edge.demo.run_demo)
    planner = Planner(model="cnn_residual")
    intr = planner.intrinsics("rtp")
    reg = RTP_REGIONS["A"]
    r, a = 0.6 * reg.radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
    phantom = Phantom(reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a), rng.uniform(-np.pi, np.pi))
    rgb, depth = render_scene(phantom, rng)
    with tempfile.TemporaryDirectory() as tmp:  # through the files the camera would deliver
        ip, dp = Path(tmp) / "exam-image.png", Path(tmp) / "exam-depth.npy"
        cv2.imwrite(str(ip), rgb[:, :, ::-1])
        np.save(dp, depth)
        img, dep = read_image(ip, intr), read_depth(dp, intr)
    plan_exam(planner, img, dep, allow_partial=True)  # cold: caches, solver, imports
    with recorded_make_safe() as calls:
        plan_exam(planner, img, dep, allow_partial=True)
    cpu = []
    for _ in range(3):
        c0 = time.process_time()
        plan_exam(planner, img, dep, allow_partial=True)
        cpu.append(time.process_time() - c0)
    return calls, cpu


def exam_replay(seed: int, runs: int) -> None:
    """Replay a warm exam's make_safe calls ``runs`` times: CPU per exam, per stage."""

    calls, exam_cpu = _exam_calls(seed)
    spent: dict = {}

    class Timed:
        """A stage whose ``run`` adds its CPU time to ``spent``."""

        def __init__(self, stage):
            self.stage, self.name = stage, stage.name

        def run(self, draft):
            c0 = time.process_time()
            try:
                return self.stage.run(draft)
            finally:
                spent[self.name] = spent.get(self.name, 0.0) + time.process_time() - c0

    real = pipeline.STAGES
    with_toppra = tuple(_ToppraRetime() if isinstance(s, RetimeStage) else s for s in real)
    timed_names = ("collision", "retime", "verify")
    totals, per_stage = [], {n: [] for n in timed_names}
    ref_retime, ref_durations, durations = [], [], []
    try:
        for _ in range(runs):
            for stages, out in ((real, durations), (with_toppra, ref_durations)):  # alternated
                pipeline.STAGES = tuple(Timed(s) for s in stages)
                spent.clear()
                c0 = time.process_time()
                out.clear()
                for a, k, outcome in calls:
                    try:
                        out.append(pipeline.make_safe(*a, **k).duration)
                        got = "accepted"
                    except Refusal as exc:
                        got = type(exc).__name__
                    if got != outcome:
                        raise RuntimeError(f"replayed make_safe: {got}, recorded {outcome}")
                if stages is real:
                    totals.append(time.process_time() - c0)
                    for n in timed_names:
                        per_stage[n].append(spent.get(n, 0.0))
                else:
                    ref_retime.append(spent.get("retime", 0.0))
    finally:
        pipeline.STAGES = real

    def fmt(x) -> str:
        return f"p50 {_pct(x, 50):6.3f} s [{min(x):.3f}, {max(x):.3f}]"

    tasks = [a[3] for a, _, _ in calls]
    print(f"exam (demo scene, seed {seed}): {len(calls)} make_safe calls ({tasks.count('rtp')} rtp, "
          f"{tasks.count('wpp')} wpp, {tasks.count('transfer')} transfer; "
          f"{sum(o != 'accepted' for _, _, o in calls)} refused), {runs} replays, CPU per exam, 1 core")
    print(f"  make_safe      {fmt(totals)}   (issue 10: whole exam < 2 s warm; issue 12: <= 1 s)")
    for n in timed_names:
        print(f"  {n:<14} {fmt(per_stage[n])}   share {100 * _pct(per_stage[n], 50) / _pct(totals, 50):5.1f}%")
    change = max(abs(a / b - 1.0) for a, b in zip(durations, ref_durations)) if durations else 0.0
    print(f"  retime, toppra {fmt(ref_retime)}   (the previous stages 4-5, alternated; max plan duration change "
          f"{100 * change:.3f}%)")
    print(f"  warm exam      {fmt(exam_cpu)}   (plan_exam: perception, model, IK, conditioning, safety)")


if __name__ == "__main__":
    main()
