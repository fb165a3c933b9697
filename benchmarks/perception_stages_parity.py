"""Issue 12 (P, session of 2026-12-17): every perception stage of this tree beside the same stage of
an old snapshot, on the parity frames, in one process: outputs compared bit for bit (arrays, their
signs of zero, NaN places), refusals compared by type and message.

Recipe (the old code as a renamed snapshot, importable beside the new)::

    git archive <commit> | tar -x -C /tmp/P/head
    cp -r /tmp/P/head/deepmp_edge /tmp/P/old/deepmp_edge_old      # + safety/, zoo/, export/ inside it
    grep -rl deepmp_edge --include=*.py /tmp/P/old | xargs sed -i 's/\\bdeepmp_edge\\b/deepmp_edge_old/g'
    OLD=/tmp/P/old python benchmarks/perception_stages_parity.py [EVERY]   # every EVERY-th frame (default all)

Frames: data/rtp-rgbd, data/gate-extra, data/heldout/rtp-rgbd, data/shift/rtp-rgbd (validated as the
planner validates them; a set absent from data/ is simulated, benchmarks/parity_frames.py) and the
180 non-phantom frames. The printed times are not alternated (the new stage runs first on each
frame): use benchmarks/warm_plan_ab.py or perception_ab.py for speed.
"""
import dataclasses
import os
import sys
import time
from dataclasses import replace

sys.path.insert(0, os.environ.get("OLD", "/tmp/P/old"))
import deepmp_edge  # noqa: E402  (before numpy: one OpenBLAS thread)
import numpy as np  # noqa: E402

import parity_frames  # noqa: E402  (the frames, generated on a fresh clone)

frame_ids = parity_frames.frame_ids


def load(k, i):
    from deepmp_edge.io.inputs import check_depth, check_image
    from deepmp_edge.core.camera import D435I
    rgb, d = parity_frames.load(k, i)
    return check_image(rgb, D435I), check_depth(d, D435I)


import deepmp_edge.planning.planner as NPl, deepmp_edge_old.planning.planner as OPl
import deepmp_edge.safety.scene as NS, deepmp_edge_old.safety.scene as OS
import deepmp_edge.planning.perception as NP, deepmp_edge_old.planning.perception as OP
import deepmp_edge.planning.consistency as NC, deepmp_edge_old.planning.consistency as OC
import deepmp_edge.core.frame_ood as NF, deepmp_edge_old.core.frame_ood as OF
import deepmp_edge.core.preprocess as NPr, deepmp_edge_old.core.preprocess as OPr
import deepmp_edge.io.inputs as NI, deepmp_edge_old.io.inputs as OI
from deepmp_edge.core.camera import D435I, camera_extrinsics
def flat(x, pre="", out=None):
    out = {} if out is None else out
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        for f in dataclasses.fields(x):
            if f.name.startswith("_") or f.name in ("frame",): continue
            flat(getattr(x, f.name), pre + "." + f.name, out)
    elif isinstance(x, (tuple, list)):
        for i, v in enumerate(x): flat(v, f"{pre}[{i}]", out)
    elif hasattr(x, "phantom_vertices"):  # Scene
        for k in ("table_height", "phantom_vertices", "phantom_faces"): flat(getattr(x, k), pre + "." + k, out)
        flat(x._raster, pre + "._raster", out)
    elif isinstance(x, dict):
        for k, v in x.items(): flat(v, f"{pre}[{k}]", out)
    else:
        out[pre] = x
    return out
def run(f):
    try: return flat(f())
    except Exception as e: return {"exc": f"{type(e).__name__}: {e}"}
def same(a, b):
    if a.keys() != b.keys(): return False, "keys"
    worst = 0.0
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, str) or isinstance(y, str) or x is None or y is None:
            if x != y: return False, f"{k}: {x!r} vs {y!r}"
            continue
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape: return False, f"{k} shape"
        if x.dtype.kind == "O":
            if not all(np.array_equal(np.asarray(p), np.asarray(q)) for p, q in zip(x.ravel(), y.ravel())): return False, k
            continue
        if not (np.array_equal(x, y, equal_nan=True) and np.array_equal(np.signbit(x), np.signbit(y))):
            d = np.nanmax(np.abs(x.astype(float) - y.astype(float))) if x.size else 0
            return False, f"{k}: max diff {d:.3g}"
    return True, ""
npl, opl = NPl.Planner(threads=1), OPl.Planner(threads=1)
ids = frame_ids(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
counts, diffs = {}, []
T = {}
for j, (kk, ii) in enumerate(ids):
    rgb, d = load(kk, ii)
    ext = camera_extrinsics()
    def stages(P, S, C, F, Pr, I, pl):
        fr = pl.frame(rgb, d)
        try: e = S.level_camera(fr.depth, fr.intrinsics, fr.extrinsics).extrinsics
        except Exception: e = ext
        a = (fr.depth, fr.intrinsics, e)
        return {
            "check_depth": lambda: I.check_depth(d, D435I), "check_image": lambda: I.check_image(rgb, D435I),
            "frame_features": lambda: F.frame_features(fr.image, fr.depth),
            "level_camera": lambda: S.level_camera(fr.depth, fr.intrinsics, fr.extrinsics),
            "depth_heights": lambda: P.depth_heights(*a),
            "check_phantom": lambda: P.check_phantom(*a, config=pl.config),
            "consistency": lambda: C.check_frame_consistency(fr.image, *a, config=pl.config.consistency),
            "scene": lambda: S.scene_from_depth(*a, replace(pl.config.scene, level=False)),
            "scene_levelling": lambda: S.scene_from_depth(fr.depth, fr.intrinsics, fr.extrinsics, pl.config.scene),
            "detect_nipple": lambda: P.detect_nipple(fr.image, *a),
            "estimate_yaw": lambda: P.estimate_yaw(*a),
            "image_tensor": lambda: Pr.image_tensor(fr.image),
            "perceive": lambda: pl.perceive(fr, "rtp"),
        }
    sn = stages(NP, NS, NC, NF, NPr, NI, npl); so = stages(OP, OS, OC, OF, OPr, OI, opl)
    for st in sn:
        t0 = time.perf_counter(); a = run(sn[st]); t1 = time.perf_counter(); b = run(so[st]); t2 = time.perf_counter()
        T.setdefault(st, [0, 0]); T[st][0] += t1 - t0; T[st][1] += t2 - t1
        ok, why = same(a, b)
        c = counts.setdefault(st, [0, 0, 0]); c[0] += ok; c[1] += not ok; c[2] += "exc" in a
        if not ok: diffs.append((kk, ii, st, why)); print("DIFF", kk, ii, st, why, flush=True)
    if j % 100 == 0: print(j, flush=True)
print(f"{len(ids)} frames")
for st, (s, n, e) in counts.items():
    print(f"{st:18s} identical {s:5d} differ {n:4d} (refused/raised {e:4d})  time new/old {T[st][0]/T[st][1]:.3f}")
