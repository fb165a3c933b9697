"""Time a rehearsal: ``python -m deepmp_edge.rehearsal.bench PLAN.json DEPTH.npy [--repeat N] [--sweep]``.

Prints the wall and CPU time of :func:`deepmp_edge.rehearsal.rehearse_plan` (plan file read,
scene from the depth, model build, 1 kHz rollout, evaluation) per run, their median and range,
and the simulated seconds per wall second. ``--long K`` also times a synthetic examination of
K wedge paths made from the plan's own segments (its reach, first transfer and first wedge path,
then the wedge path run K times forth and K - 1 times back), to show how the time scales with
the length of an examination.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from deepmp_edge.rehearsal import load_plan, rehearse_plan, scene_for_depth
from deepmp_edge.rehearsal.plan import PlanTimeline, Segment


def _long_exam(tl, k: int):
    wpp = [s for s in tl.segments if s.task == "wpp"]
    if not wpp:
        raise SystemExit("--long needs a plan with a wedge path")
    w = wpp[0]
    head = slice(0, w.start + 1)
    fwd_q, fwd_qd = tl.q[w.start : w.end + 1], tl.qd[w.start : w.end + 1]
    back_q, back_qd = fwd_q[::-1], -fwd_qd[::-1]
    qs, qds, segs = [tl.q[head]], [tl.qd[head]], [Segment(s.index, s.task, s.start, s.end, s.model)
                                                     for s in tl.segments if s.end <= w.start]
    n = w.start
    for i in range(2 * k - 1):
        q, qd = (fwd_q, fwd_qd) if i % 2 == 0 else (back_q, back_qd)
        qs.append(q[1:])
        qds.append(qd[1:])
        segs.append(Segment(len(segs), "wpp" if i % 2 == 0 else "transfer", n, n + len(q) - 1))
        n += len(q) - 1
    q, qd = np.vstack(qs), np.vstack(qds)
    dt = float(np.median(np.diff(tl.t)))
    return PlanTimeline(dt * np.arange(len(q)), q, qd, tuple(segs), "exam")


def _time(fn, repeat: int) -> list[tuple[float, float]]:
    out = []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        out.append((time.perf_counter() - w, time.process_time() - c))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("plan")
    ap.add_argument("depth")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--long", type=int, default=0)
    a = ap.parse_args(argv)
    rehearse_plan(a.plan, a.depth, raise_on_fail=False)  # warm: imports, URDF, pinocchio
    tl = load_plan(a.plan)
    runs = [("plan file", tl, lambda sweep: rehearse_plan(a.plan, a.depth, sweep=sweep, raise_on_fail=False))]
    if a.long:
        long, scene = _long_exam(tl, a.long), scene_for_depth(a.depth)
        runs.append((f"{a.long}-wedge synthetic exam", long,
                     lambda sweep: rehearse_plan(long, scene=scene, sweep=sweep, raise_on_fail=False)))
    for name, timeline, fn in runs:
        sim_s = float(timeline.t[-1])
        for sweep in (False, True) if a.sweep else (False,):
            t = np.array(_time(lambda: fn(sweep), a.repeat))
            label = name + (" + sweep (9 cases, 8 new)" if sweep else "")
            print(f"{label:<42} plan {sim_s:6.2f} s: wall median {np.median(t[:, 0]):6.2f} s "
                  f"(range {t[:, 0].min():.2f}-{t[:, 0].max():.2f}), cpu median {np.median(t[:, 1]):6.2f} s, "
                  f"{sim_s / np.median(t[:, 0]):5.1f} x real time, n = {a.repeat}")

if __name__ == "__main__":
    main()
