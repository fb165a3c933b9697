"""Issue 12: the perception path's verdicts before and after (development script, kept to show how
the numbers of the issue-12 perception commits were measured).

Recipe (the old code as a renamed snapshot of a commit, importable beside the new)::

    git archive <commit> | tar -x -C /tmp/p/head
    cp -r /tmp/p/head/deepmp_edge /tmp/p/old/deepmp_edge_old   # + safety/, zoo/, export/ inside it
    grep -rl deepmp_edge --include=*.py /tmp/p/old | xargs sed -i 's/\\bdeepmp_edge\\b/deepmp_edge_old/g'
    python benchmarks/perception_parity.py nonph                      # optional: the non-phantom frames, made once
    SUBSET=1 PYTHONPATH=/tmp/p/old python benchmarks/perception_parity.py record deepmp_edge_old old.pkl
    SUBSET=1 python benchmarks/perception_parity.py record deepmp_edge new.pkl
    PYTHONPATH=/tmp/p/old python benchmarks/perception_parity.py compare old.pkl new.pkl

``record`` runs every stage of ``perceive`` (level_camera, check_phantom, texture, the consistency
check, scene_from_depth, detect_nipple, estimate_yaw) and the frame gate's parts on every frame,
each on its own (a refusal does not stop the later stages), and keeps their outputs or messages;
``compare`` reports per stage how many frames differ, are bit-identical, the worst relative
difference, and the refusal chain derived from the stages (perceive's order, then the gate).
SUBSET=1: data/rtp-rgbd (545) + the first 300 of data/gate-extra (in-domain), data/shift/rtp-rgbd
(48) and the 180 non-phantom frames; SHARD=i/n records every n-th frame from the i-th. A set absent
from data/ (a fresh clone) is simulated by the project's generator (benchmarks/parity_frames.py).
"""
import sys
import numpy as np, os

from parity_frames import frame_ids, load, nonphantom  # the frames, generated on a fresh clone


def make_nonph():
    print(len(nonphantom()["rgb"]), "non-phantom frames")


def record():

    import sys, os, pickle, importlib, time, numpy as np
    from dataclasses import replace, asdict
    pkg = sys.argv[1]
    M = lambda m: importlib.import_module(f"{pkg}.{m}")
    planner = M("planning.planner"); scene_m = M("safety.scene"); perc = M("planning.perception"); cons = M("planning.consistency")
    surface = M("planning.surface")
    pl = planner.Planner(threads=1); cfg = pl.config; gate = pl.frame_gate()
    ids = frame_ids()
    if os.environ.get("SUBSET") == "1":  # 845 in-domain (data/rtp-rgbd 545 + the first 300 of data/gate-extra), shift 48, non-phantom 180
        extra = [x for x in ids if x[0] == "extra"][:300]
        ids = [x for x in ids if x[0] in ("rtp", "shift", "nonph")] + extra
    sh = os.environ.get("SHARD")
    if sh:
        i, n = (int(v) for v in sh.split("/"))
        ids = ids[i::n]
    if len(sys.argv) > 3:
        ids = ids[:: max(1, len(ids) // int(sys.argv[3]))]
    def run(f):
        try:
            return ("ok", f())
        except Exception as e:
            return ("err", type(e).__name__ + ": " + str(e).splitlines()[0])
    out = {}
    import os
    CHAIN = os.environ.get('CHAIN') == '1'
    t0 = time.time()
    for n, (k, i) in enumerate(ids):
        rgb, d = load(k, i)
        r = {}
        fr = pl.frame(rgb, d, "rtp")
        r["gate"] = run(lambda: gate.parts(fr.image, fr.depth))
        cam = run(lambda: scene_m.level_camera(fr.depth, fr.intrinsics, fr.extrinsics))
        r["level"] = cam if cam[0] == "err" else ("ok", (cam[1].tilt, cam[1].offset, cam[1].inliers, cam[1].extrinsics))
        if cam[0] == "ok":
            f2 = replace(fr, extrinsics=cam[1].extrinsics)
            a = (f2.depth, f2.intrinsics, f2.extrinsics)
            r["phantom"] = run(lambda: tuple(asdict(perc.check_phantom(*a, config=cfg)).values()))
            r["texture"] = run(lambda: cons.texture_stats(f2.image, cfg.consistency))
            r["check_consistency"] = run(lambda: cons.check_frame_consistency(f2.image, *a, config=cfg.consistency))
            sc = run(lambda: scene_m.scene_from_depth(*a, replace(cfg.scene, level=False)))
            r["scene"] = sc if sc[0] == "err" else ("ok", (sc[1].table_height, sc[1].phantom_vertices.copy(), sc[1].phantom_faces.copy(), sc[1]._raster[0], sc[1]._raster[1]))
            r["nipple"] = run(lambda: (lambda x: (x.pixel, x.position))(perc.detect_nipple(f2.image, *a)))
            r["yaw"] = run(lambda: perc.estimate_yaw(*a))
        if CHAIN:
            r["chain"] = run(lambda: (lambda p: (tuple(asdict(p.shape).values()), p.nipple.pixel, p.nipple.position, p.yaw, p.scene.table_height, p.nipple_contact.point))(pl.perceive(fr, "rtp")))
        out[(k, i)] = r
        if n % 100 == 0:
            print(n, len(ids), f"{time.time() - t0:.0f}s", flush=True)
            pickle.dump(out, open(sys.argv[2], "wb"))
    pickle.dump(out, open(sys.argv[2], "wb"))
    print("done", len(out), f"{time.time() - t0:.0f}s")


def compare():
    import pickle, sys, numpy as np
    from collections import Counter
    from dataclasses import asdict
    def load_all(arg):
        out = {}
        for f in arg.split(","):
            out.update(pickle.load(open(f, "rb")))
        return out
    A = load_all(sys.argv[1]); B = load_all(sys.argv[2])
    from deepmp_edge.planning.config import PlanningConfig
    from deepmp_edge.io.frame_gate import load_frame_gate
    cfg = PlanningConfig(); thr = load_frame_gate().threshold
    def flat(x):
        if x is None or isinstance(x, (str, bool)): return [x]
        if hasattr(x, "__dataclass_fields__"): x = list(asdict(x).values())
        if isinstance(x, (tuple, list)): return [z for y in x for z in flat(y)]
        return [np.asarray(x, float)]
    def close(x, y, tol):
        fx, fy = flat(x), flat(y)
        if len(fx) != len(fy): return False, np.inf
        worst = 0.0
        for a, b in zip(fx, fy):
            if not isinstance(a, np.ndarray) or not isinstance(b, np.ndarray):
                if a != b: return False, np.inf
                continue
            if a.shape != b.shape: return False, np.inf
            both = np.isfinite(a) & np.isfinite(b)
            if not np.array_equal(np.isfinite(a), np.isfinite(b)) or not np.array_equal(a[~both], b[~both]): return False, np.inf
            if both.any(): worst = max(worst, float(np.max(np.abs(a[both] - b[both]) / np.maximum(1, np.abs(b[both])))))
        return worst <= tol, worst
    def chain(r):
        for st in ("level", "phantom", "check_consistency", "scene", "nipple", "yaw"):
            if st not in r: return st
            if r[st][0] == "err": return st + ": " + r[st][1][:80]
            if st == "level":
                tilt, off = r[st][1][:2]
                if tilt > cfg.max_camera_tilt or abs(off) > cfg.max_camera_offset: return "camera"
        g = r["gate"]
        if g[0] == "err" or not np.isfinite(np.max(g[1])) or np.max(g[1]) > thr: return "frame gate"
        return "accepted"
    keys = [k for k in A if k in B]
    print("frames", len(keys), "of", len(A), len(B))
    tol = {"gate": 0, "level": 0, "phantom": 1e-12, "texture": 0, "check_consistency": 0, "scene": 0, "nipple": 1e-12, "yaw": 1e-10}
    worst = Counter(); diffs = Counter(); exact = Counter(); cnt = Counter()
    for k in keys:
        for st, t in tol.items():
            if st not in A[k] and st not in B[k]: continue
            cnt[st] += 1
            a, b = A[k].get(st), B[k].get(st)
            if a is None or b is None or a[0] != b[0]: diffs[st] += 1; print("DIFF", st, k, str(a)[:150], str(b)[:150]); continue
            if a[0] == "err":
                if a[1] != b[1]: diffs[st] += 1; print("MSG", st, k, a[1][:100], "|", b[1][:100])
                else: exact[st] += 1
                continue
            ok, w = close(a[1], b[1], t)
            worst[st] = max(worst[st], w)
            if not ok: diffs[st] += 1; print("VAL", st, k, w)
            elif w == 0: exact[st] += 1
    for st in tol:
        print(f"{st}: {cnt[st]} frames, {diffs[st]} differ, {exact[st]} bit-identical, worst rel diff {worst[st]:.2e}")
    ca = {k: chain(A[k]) for k in keys}; cb = {k: chain(B[k]) for k in keys}
    print("chain verdicts differ:", sum(ca[k] != cb[k] for k in keys))
    for grp in ("rtp", "extra", "heldout", "shift", "nonph"):
        ks = [k for k in keys if k[0] == grp]
        if not ks: continue
        sa = Counter(ca[k].split(":")[0] for k in ks); sb = Counter(cb[k].split(":")[0] for k in ks)
        print(grp, len(ks), "old", dict(sa), "new", dict(sb))


if __name__ == "__main__":
    cmd = sys.argv.pop(1)
    {"nonph": make_nonph, "record": record, "compare": compare}[cmd]()
