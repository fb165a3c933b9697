"""Issue 11: the frame gate's dome statistic (core.frame_ood format 3), before vs after, per frame.

Development script behind ``benchmarks/results/frame-gate-dome.md``. 'before' is the same gate's
first three statistics (issue 10's gate: the same fit, the same threshold 4.11), 'after' all four;
the stage is what ``Planner.perceive`` (``bench.refusals.frame_verdict``) says with the committed
zoo, so the earlier stages are today's code.

Usage::

    python benchmarks/frame_gate_dome.py chain OUT.npz RTP_RGBD_FOLDER    # every frame of a dataset folder
    python benchmarks/frame_gate_dome.py tasks OUT.npz SEED N             # N fresh task scenes (exam/reach alternately)
    python benchmarks/frame_gate_dome.py summary OUT.npz ...              # before/after refusals, Wilson 95 %

``chain`` also stores the frame's gate features and the sample's domain parameters (for the
development analysis); ``tasks`` draws scenes as ``bench/ae_gate.py`` does
(``bench.task.draw_task_scene``, training domain).
"""
import deepmp_edge  # noqa: F401  (thread settings before numpy)
import json
import sys
import time
from pathlib import Path

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.refusals import frame_verdict
from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.core.camera import D435I
from deepmp_edge.core.frame_ood import FrameOODConfig, frame_features
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.planning.planner import Planner
from deepmp_edge.sim.layout import dataset_ids


def chain(out: str, folder: str) -> None:
    root, pl = Path(folder), Planner(threads=1)
    ids = list(dataset_ids(root, "rtp-rgbd"))
    st, parts, feats, params = [], [], [], []
    t0 = time.time()
    for i in ids:
        rgb, dep = read_image(root / "color_img" / f"{i}.png", D435I), read_depth(root / "depth" / f"{i}.npy", D435I)
        v = frame_verdict(pl, rgb, dep, "rtp", raw=True)
        st.append(v.stage or "")
        parts.append(v.parts)
        feats.append(frame_features(rgb, dep, FrameOODConfig()))
        meta = root / "meta" / f"{i}.json"
        params.append(json.dumps(json.loads(meta.read_text()).get("domain_params", {})) if meta.exists() else "{}")
    np.savez(out, ids=np.array(ids), stages=np.array(st), parts=np.array(parts), feats=np.array(feats),
             params=np.array(params), threshold=pl.frame_gate().threshold)
    print(out, len(ids), f"{time.time() - t0:.0f} s", {s: st.count(s) for s in set(st)})


def tasks(out: str, seed: int, n: int) -> None:
    pl, rng = Planner(threads=1), np.random.default_rng(seed)
    st, parts = [], []
    t0 = time.time()
    for i in range(n):
        _, rgb, depth = draw_task_scene(rng, "train", exam=(i % 2 == 0))
        v = frame_verdict(pl, rgb, depth, "rtp")
        st.append(v.stage or "")
        parts.append(v.parts)
        if (i + 1) % 50 == 0:
            print(i + 1, f"{time.time() - t0:.0f} s", {s: st.count(s) for s in set(st)}, flush=True)
    np.savez(out, stages=np.array(st), parts=np.array(parts), exam=np.arange(n) % 2 == 0, seed=seed,
             threshold=pl.frame_gate().threshold)


def summary(path: str) -> dict:
    """Refusals before (three statistics) and after (four), by the gate and by the whole chain."""
    d = np.load(path)
    t = float(d["threshold"]) if "threshold" in d.files else Planner(threads=1).frame_gate().threshold
    p, st = d["parts"], list(d["stages"])
    up = np.array([s not in ("", "frame gate") for s in st])  # refused before the gate
    before, after = p[:, :3].max(1) > t, p.max(1) > t
    n = len(st)
    return {"n": n, "gate before": stats.proportion_ci(int(before.sum()), n), "gate after": stats.proportion_ci(int(after.sum()), n),
            "chain before": stats.proportion_ci(int((up | before).sum()), n), "chain after": stats.proportion_ci(int((up | after).sum()), n),
            "stages before gate": {s: st.count(s) for s in set(st) if s not in ("", "frame gate")},
            "newly refused": int((after & ~before & ~up).sum()), "dome max": float(p[:, 3].max()),
            "dome max passed": float(p[~up, 3].max()) if (~up).any() else None}


if __name__ == "__main__":
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "chain":
        chain(*args)
    elif cmd == "tasks":
        tasks(args[0], int(args[1]), int(args[2]))
    else:
        for a in args:
            print(a, json.dumps(summary(a)))
