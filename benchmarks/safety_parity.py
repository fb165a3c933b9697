"""Issue 12 (S): the safety stage's and the kinematics' verdicts before and after (development
script, kept to show how the same-safety claims of the issue-12 safety commits were checked).

Two source trees are run side by side: the tree as it is, and a copy of it with the safety files
as they were at a commit (``deepmp_edge`` mapped onto a directory through the editable install's
finder, so everything else is the same code)::

    mkdir /tmp/old && tar -C . --exclude ./.venv --exclude ./.git --exclude ./runs -cf - . | tar -C /tmp/old -xf -
    for f in safety/verify.py ...; do git show <commit>:$f > /tmp/old/$f; done
    python benchmarks/safety_parity.py record /tmp/old old.pkl    # every make_safe call and exam, old tree
    python benchmarks/safety_parity.py compare . old.pkl          # replay the calls, rerun the exams, new tree

``record`` plans a warm exam (``allow_partial``) on each frame (the bench latency frame, the demo
scene out/demo, and every frame under ``--scenes`` DIR/*/color_img, e.g. ``deepmp-edge dataset
generate rtp-rgbd --samples 3 --seed S``) and keeps every make_safe call's inputs and outcome (the
1 kHz arrays and every check, or the refusal's class, message and checks) and the exam's result
flattened to its leaves; ``compare`` replays each call and reruns each exam in the other tree and
counts what is not bit-identical. Stage 2's qpOASES solver is cached per problem size and hot-starts
from the last problem it solved, so a call replayed in another process history may differ in the
last bits of its projection (and so of its plan) in either tree: the exams, run in their own
order, are the check; a replayed call that differs is replayed in both trees and compared there.
"""

from __future__ import annotations

import argparse
import glob
import pickle
import sys
from pathlib import Path


def _map_tree(tree: str) -> None:
    import __editable___deepmp_edge_0_1_0_finder as finder  # the venv's editable install

    tree = str(Path(tree).resolve())
    finder.MAPPING.update({"deepmp_edge": f"{tree}/deepmp_edge", "deepmp_edge.export": f"{tree}/export",
                           "deepmp_edge.safety": f"{tree}/safety", "deepmp_edge.zoo": f"{tree}/zoo"})
    import deepmp_edge

    if not deepmp_edge.__file__.startswith(tree):
        raise SystemExit(f"deepmp_edge imported from {deepmp_edge.__file__}, not {tree}")


def _frames(planner, scenes: str | None) -> dict:
    from deepmp_edge.bench.plan_latency import demo_frame
    from deepmp_edge.io.inputs import read_depth, read_image

    root = Path(__file__).resolve().parents[1]
    intr = planner.intrinsics("rtp")
    out = {"bench": demo_frame(),
           "demo": (read_image(root / "out/demo/exam-image.png", intr), read_depth(root / "out/demo/exam-depth.npy", intr))}
    for img in sorted(glob.glob(f"{scenes}/*/color_img/*.png")) if scenes else []:
        p = Path(img)
        out[f"{p.parents[1].name}/{p.stem}"] = (read_image(p, intr), read_depth(p.parents[1] / "depth" / f"{p.stem}.npy", intr))
    return out


def _plan(sp) -> dict:
    return dict(t=sp.t, q=sp.q, qd=sp.qd, qdd=sp.qdd, s=sp.s, w=sp.weights,
                checks=[(c.name, c.value, c.limit, c.passed) for c in sp.report.checks])


def _refusal(exc) -> tuple:
    rep = getattr(exc, "report", None)
    return type(exc).__name__, str(exc), None if rep is None else [(c.name, c.value, c.limit, c.passed) for c in rep.checks]


def _flatten(x, pre: str = "") -> dict:
    """Every array, number and string reachable in an exam result, by path (plans by their arrays)."""
    import numpy as np

    if hasattr(x, "qdd") and hasattr(x, "report"):
        return {f"{pre}.{k}": v for k, v in _plan(x).items()}
    if isinstance(x, (np.ndarray, int, float, str, bool)) or x is None:
        return {pre: x}
    if isinstance(x, (list, tuple)):
        return {k: v for i, e in enumerate(x) for k, v in _flatten(e, f"{pre}[{i}]").items()}
    if isinstance(x, dict):
        return {k: v for key, e in x.items() for k, v in _flatten(e, f"{pre}.{key}").items()}
    d = getattr(x, "__dict__", None)
    if d is None and hasattr(x, "__dataclass_fields__"):
        d = {k: getattr(x, k) for k in x.__dataclass_fields__}
    if d is None:
        return {pre: repr(x)[:200]}
    return {k: v for key, e in d.items() if key != "report" for k, v in _flatten(e, f"{pre}.{key}").items()}


def _same(a, b) -> bool:
    import numpy as np

    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return a == b


def _exam(planner, rgb, depth) -> dict:
    from deepmp_edge.core.errors import Refusal
    from deepmp_edge.planning.exam import plan_exam

    try:
        return _flatten(plan_exam(planner, rgb, depth, allow_partial=True))
    except Refusal as exc:
        return {"refused": (type(exc).__name__, str(exc))}


def record(out: str, scenes: str | None) -> None:
    import deepmp_edge.safety as safety
    from deepmp_edge.core.errors import Refusal
    from deepmp_edge.planning.planner import Planner

    planner = Planner(model="cnn_residual", threads=1)
    real, rec = safety.make_safe, {}
    for name, (rgb, depth) in _frames(planner, scenes).items():
        _exam(planner, rgb, depth)  # warm
        calls = []

        def recorded(*a, **k):
            try:
                sp = real(*a, **k)
            except Refusal as exc:
                calls.append((a, k, _refusal(exc)))
                raise
            calls.append((a, k, _plan(sp)))
            return sp

        safety.make_safe = recorded
        try:
            exam = _exam(planner, rgb, depth)
        finally:
            safety.make_safe = real
        rec[name] = {"calls": calls, "exam": exam}
        print(f"{name}: {len(calls)} make_safe calls, {sum(isinstance(o, tuple) for *_, o in calls)} refused", flush=True)
    with open(out, "wb") as fh:
        pickle.dump(rec, fh)


def compare(base: str, scenes: str | None) -> int:
    import deepmp_edge.safety as safety
    from deepmp_edge.core.errors import Refusal
    from deepmp_edge.planning.planner import Planner

    with open(base, "rb") as fh:
        rec = pickle.load(fh)
    n_calls = bad_calls = bad_exams = 0
    for name, r in rec.items():
        for i, (a, k, want) in enumerate(r["calls"]):
            n_calls += 1
            try:
                got = _plan(safety.make_safe(*a, **k))
            except Refusal as exc:
                got = _refusal(exc)
            if not _same(got, want):
                bad_calls += 1
                print(f"DIFF {name} make_safe call {i} ({a[3]})")
    planner = Planner(model="cnn_residual", threads=1)
    frames = _frames(planner, scenes)
    for name, r in rec.items():
        _exam(planner, *frames[name])  # warm, as recorded
        got = _exam(planner, *frames[name])
        diff = [k for k in set(got) | set(r["exam"]) if not _same(got.get(k, "<missing>"), r["exam"].get(k, "<missing>"))]
        if diff:
            bad_exams += 1
            print(f"DIFF {name} exam: {len(diff)} fields, e.g. {sorted(diff)[:3]}")
    print(f"make_safe replay: {n_calls} calls, {bad_calls} differ; exams: {len(rec)} rerun, {bad_exams} differ")
    return int(bad_calls or bad_exams)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["record", "compare"])
    ap.add_argument("tree", help="source tree to run (. for this one)")
    ap.add_argument("pickle", help="record: output; compare: the recording to compare with")
    ap.add_argument("--scenes", help="directory of generated datasets (DIR/*/color_img/*.png)")
    args = ap.parse_args()
    _map_tree(args.tree)
    if args.command == "record":
        record(args.pickle, args.scenes)
    else:
        sys.exit(compare(args.pickle, args.scenes))


if __name__ == "__main__":
    main()
