"""Issue 12 (S): alternated in-process A/B of safety-stage changes (development script, kept to
show how the ratios in benchmarks/results/safety_stage.md were measured).

``record`` keeps the make_safe calls of the bench latency frame (the warm Planner.plan RTP call,
then one warm exam); ``compare`` loads the old versions of the named modules from a copy of the
tree (``OLD/<path>``), and alternates, in one process, replays with the old functions swapped in
for the new ones (every module's reference to a function of those modules) and with the new
ones: CPU per replay (p50 of ``--reps`` per pair), and each stage's wall time from the reports::

    mkdir /tmp/old && git archive <commit> | tar -x -C /tmp/old
    python benchmarks/safety_swap_ab.py record calls.pkl
    python benchmarks/safety_swap_ab.py compare calls.pkl /tmp/old safety/contact_rules.py deepmp_edge/core/promp.py

Classes are not swapped (the recorded inputs are instances of the new ones). Pickled scenes are
made read-only again (the stage caches per-scene indices only for read-only arrays, as a scene
built by ``scene_from_depth`` is).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import pickle
import sys
import time
import types

import deepmp_edge  # noqa: F401  (single-threaded BLAS before numpy)
import numpy as np


def record(out: str) -> None:
    from deepmp_edge.bench.plan_latency import demo_frame
    from deepmp_edge.bench.safety_stage import recorded_make_safe
    from deepmp_edge.planning.exam import plan_exam
    from deepmp_edge.planning.planner import Planner

    planner = Planner(model="cnn_residual", threads=1)
    rgb, depth = demo_frame()
    planner.plan(rgb, depth, "rtp")
    plan_exam(planner, rgb, depth, allow_partial=True)  # warm
    with recorded_make_safe() as calls:  # bench/safety_stage's recorder
        planner.plan(rgb, depth, "rtp")
        plan_exam(planner, rgb, depth, allow_partial=True)
    with open(out, "wb") as fh:
        pickle.dump(calls, fh)
    print(f"{len(calls)} make_safe calls: {[a[3] for a, _, _ in calls]}")


def _swaps(old_tree: str, files: list[str]) -> list:
    out = []
    for f in files:
        name = "deepmp_edge." + f[:-3].replace("/", ".").removeprefix("deepmp_edge.")
        new = importlib.import_module(name)
        spec = importlib.util.spec_from_file_location("old_" + name.replace(".", "_"), f"{old_tree}/{f}")
        old = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = old
        spec.loader.exec_module(old)
        for key, obj in vars(old).items():
            n = getattr(new, key, None)
            skip = key.startswith("__") or isinstance(obj, (types.ModuleType, type)) or not callable(obj)
            if skip or n is None or n is obj:
                continue
            out.append((n, obj))
    return out


def compare(calls_file: str, old_tree: str, files: list[str], pairs: int, reps: dict) -> None:
    import deepmp_edge.safety as safety
    from deepmp_edge.core.errors import Refusal

    swaps = _swaps(old_tree, files)

    def mode(use_old: bool) -> None:
        src = {id(a): b for a, b in swaps} if use_old else {id(b): a for a, b in swaps}
        for m in list(sys.modules.values()):
            if getattr(m, "__name__", "").startswith(("deepmp_edge", "old_")):
                for k, v in list(vars(m).items()):
                    r = src.get(id(v))
                    if r is not None:
                        setattr(m, k, r)

    with open(calls_file, "rb") as fh:
        calls = pickle.load(fh)
    for s in {id(a[2]): a[2] for a, _, _ in calls}.values():
        for arr in (s.phantom_vertices, s.phantom_faces, *s._raster):
            arr.setflags(write=False)
    wedge = [i for i, c in enumerate(calls) if c[0][3] == "wpp"][:1]
    sels = {"rtp": [0], "wedge": wedge, "exam": list(range(1, len(calls)))}
    stage: dict = {}

    def run(sel):
        for i in sel:
            a, k, _ = calls[i]
            try:
                d = safety.make_safe(*a, **k).report.durations
            except Refusal as exc:
                d = exc.report.durations
            for key, v in d.items():
                stage[key] = stage.get(key, 0.0) + v

    for m in (True, False):  # warm both
        mode(m)
        run(sels["exam"])
    res = {n: {"old": [], "new": []} for n in sels if reps[n]}
    rng = np.random.default_rng(1)
    for _ in range(pairs):
        for name, sel in sels.items():
            if not reps[name]:
                continue
            for use_old in ([True, False] if rng.random() < 0.5 else [False, True]):
                mode(use_old)
                stage.clear()
                ts = []
                for _ in range(reps[name]):
                    c0 = time.process_time()
                    run(sel)
                    ts.append((time.process_time() - c0) * 1e3)
                side = "old" if use_old else "new"
                res[name][side].append(float(np.median(ts)))
                for key, v in stage.items():
                    res[name].setdefault(f"{side} {key}", []).append(v / reps[name])
    mode(False)
    boot_rng = np.random.default_rng(0)
    print(f"swapped {len(swaps)} functions of {files}")
    for name, d in res.items():
        o, n = np.array(d["old"]), np.array(d["new"])
        r = n / o
        boot = [np.median(boot_rng.choice(r, len(r))) for _ in range(4000)]
        print(f"{name}: old {np.median(o):.2f} ms, new {np.median(n):.2f} ms CPU, new/old {np.median(r):.3f} "
              f"[{np.percentile(boot, 2.5):.3f}, {np.percentile(boot, 97.5):.3f}] ({len(r)} alternated pairs)")
        for st in ("start", "projection", "collision", "retime", "verify"):
            if f"old {st}" in d:
                so, sn = np.array(d[f"old {st}"]), np.array(d[f"new {st}"])
                print(f"  {st}: old {np.median(so):.2f} ms, new {np.median(sn):.2f} ms wall, "
                      f"new/old {np.median(sn / so):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record")
    r.add_argument("calls")
    c = sub.add_parser("compare")
    c.add_argument("calls")
    c.add_argument("old_tree")
    c.add_argument("files", nargs="+", help="module paths relative to the tree, e.g. safety/contact_rules.py")
    c.add_argument("--pairs", type=int, default=12)
    c.add_argument("--reps", type=int, nargs=3, default=[10, 5, 1], metavar=("RTP", "WEDGE", "EXAM"))
    args = ap.parse_args()
    if args.command == "record":
        record(args.calls)
    else:
        reps = dict(zip(("rtp", "wedge", "exam"), args.reps))
        compare(args.calls, args.old_tree, args.files, args.pairs, reps)


if __name__ == "__main__":
    main()
