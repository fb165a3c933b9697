"""Issue 10: in-domain false refusals of the consistency check and the frame gate (and the full
refusal chain) on fresh training-domain sets, the non-phantom frames of bench accuracy, and the
shift domain's gate refusals, old gate (format 1, threshold 5.14) against the committed one.

Development script, kept to show how benchmarks/results/accuracy-false-refusals.md was measured:
it reads per-frame caches (/tmp/g/d_*.npz: the old gate's parts, the recorded Planner.perceive
stage and the descriptor-2 features of every frame, written by a loop over each folder with
deepmp_edge.bench.refusals.frame_verdict and core.frame_ood.frame_features) and re-runs the
chain with today's code on every frame the recorded run refused before the gate.
Folders: fresh rtp-rgbd seeds 81002, 81003 (measurement), 81001 and data/heldout (development),
bench non-phantom frames (seed 9001, 30 per kind and look), shift seeds 82001-82006 (40 each).
"""
import sys, json, numpy as np
from pathlib import Path
from deepmp_edge.bench import stats
from deepmp_edge.bench.refusals import frame_verdict
from deepmp_edge.core.camera import D435I
from deepmp_edge.core.frame_ood import FrameOODConfig, HEIGHT_LEVELS, AREA_FLOOR, frame_ood_scores, frame_ood_parts, PARTS
from deepmp_edge.io.frame_gate import load_frame_gate
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.planning.planner import Planner
OLD_T = 5.142794652590977
G, nl = FrameOODConfig().n_grid, len(HEIGHT_LEVELS)
def feats(d):
    x = d["feats"].copy(); x[:, G:G + nl] = np.maximum(x[:, G:G + nl], np.log10(AREA_FLOOR)); return x
pl = Planner(threads=1); gate = pl.frame_gate(); new = gate.model; T = gate.threshold
print("new gate threshold", T)
out = {}
sets = {"m81002": "/tmp/g-m81002", "m81003": "/tmp/g-m81003", "m81001 (dev)": "/tmp/g-m81001", "heldout (dev)": "data/heldout/rtp-rgbd"}
pool = {"old": [], "new": []}
for name, root in sets.items():
    key = {"m81002": "m81002", "m81003": "m81003", "m81001 (dev)": "m81001", "heldout (dev)": "heldout"}[name]
    d = np.load(f"/tmp/g/d_{key}.npz")
    ids, stages = list(d["ids"]), list(d["stages"])
    # consistency and later stages with today's code: re-run the chain on frames the recorded run refused before the gate
    cur = {}
    for i, st in zip(ids, stages):
        if st and st != "frame gate":
            rgb = read_image(Path(root) / "color_img" / f"{i}.png", D435I); dep = read_depth(Path(root) / "depth" / f"{i}.npy", D435I)
            v = frame_verdict(pl, rgb, dep); cur[i] = v.stage or ("frame gate" if v.gate_score > T else "")
    s_new = frame_ood_scores(new, feats(d)); s_old = d["parts"].max(1)
    pn = frame_ood_parts(new, feats(d)) / new.refs
    cons_new = np.array([cur.get(i, "") == "consistency" for i in ids])
    cons_old = np.array([st == "consistency" for st in stages])  # the recorded run (rules as they were when it ran)
    other_new = np.array([cur.get(i, "") not in ("", "consistency", "frame gate") for i in ids])
    n = len(ids)
    r = {"n": n,
         "old gate": stats.proportion_ci(int((s_old > OLD_T).sum()), n),
         "new gate": stats.proportion_ci(int((s_new > T).sum()), n),
         "new gate refused (ids, part)": [(i, PARTS[int(np.argmax(p))], round(float(s), 2)) for i, s, p in zip(ids, s_new, pn) if s > T],
         "consistency (recorded run)": stats.proportion_ci(int(cons_old.sum()), n),
         "consistency (today)": stats.proportion_ci(int(cons_new.sum()), n),
         "consistency today ids": [i for i, c in zip(ids, cons_new) if c],
         "combined new (consistency or gate)": stats.proportion_ci(int((cons_new | (s_new > T)).sum()), n),
         "other stages (today)": {i: cur[i] for i in ids if cur.get(i, "") not in ("", "consistency", "frame gate")},
         "full chain new": stats.proportion_ci(int((cons_new | (s_new > T) | other_new).sum()), n),
         "new score top": np.round(np.sort(s_new)[-4:], 2).tolist()}
    if "dev" not in name:
        pool["new"].append(cons_new | (s_new > T)); pool["old"].append(cons_old | (s_old > OLD_T))
        pool.setdefault("full", []).append(cons_new | (s_new > T) | other_new)
        pool.setdefault("gate", []).append(s_new > T); pool.setdefault("cons", []).append(cons_new)
    out[name] = r
    print(name, json.dumps(r), flush=True)
for k, v in pool.items():
    a = np.concatenate(v); out[f"pooled fresh (m81002+m81003) {k}"] = stats.proportion_ci(int(a.sum()), len(a))
    print("pooled", k, out[f"pooled fresh (m81002+m81003) {k}"])
# non-phantom frames of the bench (seed 9001, 30 per kind and look)
nb = np.load("/tmp/g/nonph_bench.npz")
sn = frame_ood_scores(new, feats(nb))
neg = np.concatenate([frame_ood_scores(new, feats(np.load(f"/tmp/g/d_{k}.npz"))) for k in ("m81002", "m81003")])
out["non-phantom"] = {"n": int(len(sn)), "refused": stats.proportion_ci(int((sn > T).sum()), len(sn)), "auroc_vs_fresh": stats.auroc(sn, neg),
                      "min score": float(sn.min()),
                      "by kind": {k: float(np.mean(sn[nb["kinds"] == k] > T)) for k in np.unique(nb["kinds"])}}
print("non-phantom", out["non-phantom"])
# shift: gate alone, old vs new, and the full chain stage counts (recorded with the old gate)
so, sw, st_all = [], [], []
for s in range(82001, 82007):
    d = np.load(f"/tmp/g/d_shift{s}.npz"); so.append(d["parts"].max(1)); sw.append(frame_ood_scores(new, feats(d))); st_all += list(d["stages"])
so, sw = np.concatenate(so), np.concatenate(sw)
out["shift gate alone"] = {"old": stats.proportion_ci(int((so > OLD_T).sum()), len(so)), "new": stats.proportion_ci(int((sw > T).sum()), len(sw))}
print("shift", out["shift gate alone"], {k: st_all.count(k) for k in set(st_all)})
json.dump(out, open("/tmp/g/measure.json", "w"), indent=1, default=str)
