"""``bench accuracy``'s frame-gate rows alone (issue 11), for the committed zoo's frame gate, without
rerunning the whole accuracy benchmark: the same test frames (RTP: the cards' random split;
WPP: the WPP9 split's rendered home frames) and the same non-phantom frames (30 per kind and
look, :data:`deepmp_edge.bench.eval_set.QUICK_SEED`) as ``bench accuracy``, through
:func:`deepmp_edge.bench.ood.ood_gate` (the frame gate's part; the autoencoder rows need each
model's test scores and are left to a full run).

Usage: ``python benchmarks/frame_gate_rows.py --out /tmp/frame-gate-rows`` (writes .json and .md).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from deepmp_edge.bench.accuracy import AccuracyOptions
from deepmp_edge.bench.eval_set import build_eval_set, load_task_dataset
from deepmp_edge.bench.ood import ood_gate
from deepmp_edge.bench.stats import proportion_ci
from deepmp_edge.bench.tables import zoo_cards
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.zoo import ZOO_DIR

SPLITS = {"rtp": ("random", "cnn_residual-rtp"), "wpp": ("WPP9", "cnn-wpp")}


def row(fg: dict) -> str:
    """The frame gate's row of ``bench accuracy``'s OOD table (same columns)."""
    au, rf = fg["auroc"], fg["refused"]
    cols = [au[f"{look}: {kind}"] for look in ("train", "plain") for kind in ("table only", "a box", "hand-like blob")]
    cols += [au["train: all"], au["plain: all"]]
    mean = {look: sum(v for k, v in rf.items() if k.startswith(look)) / 3 for look in ("train", "plain")}
    d = fg["in_domain_refused"]
    return ("| frame gate (zoo frame_ood.npz) | " + " | ".join(f"{v:.4g}" for v in cols)
            + f" | train {mean['train']:.2f}, plain {mean['plain']:.2f} | "
            f"{100 * d['share']:.1f} % [{100 * d['lo']:.1f}, {100 * d['hi']:.1f}] ({d['k']}/{d['n']}) |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--ood-frames", type=int, default=30)
    ap.add_argument("--out", type=Path, default=Path("/tmp/frame-gate-rows"))
    args = ap.parse_args(argv)
    t0, load0 = time.perf_counter(), os.getloadavg()
    manifest = zoo_cards(ZOO_DIR, [])
    opts = AccuracyOptions(ood_frames=args.ood_frames, threads=1)
    res: dict = {}
    for task, (split_name, mid) in SPLITS.items():
        card = manifest[mid]
        cfg = ProMPConfig.from_dict(card["promp"])
        ds, _ = load_task_dataset(task, args.data, 0, cfg, print)
        seed = int(card.get("training", {}).get("split_seed", card.get("training", {}).get("seed", 0)))
        split = make_split(split_name, ds.groups, ds.paths, seed)
        ev = build_eval_set(ds, task, split, cfg)
        fg = ood_gate(ZOO_DIR, manifest, [mid], task, ev, {}, opts)["frame_gate"]
        scores = fg.pop("in_domain_scores")
        n_neg = fg["in_domain_frames"]
        res[task] = {"split": split_name, "split_seed": seed, "frame_gate": fg, "row": row(fg),
                     "in_domain_max_score": max(scores) if scores else None,
                     "threshold": fg["threshold"], "n_test_frames": n_neg,
                     "refused_non_phantom": {k: proportion_ci(round(v * args.ood_frames), args.ood_frames)
                                             for k, v in fg["refused"].items()}}
        print(task, res[task]["row"])
    res.update(wall_s=round(time.perf_counter() - t0, 1),
               load_avg={"start": [round(v, 2) for v in load0], "end": [round(v, 2) for v in os.getloadavg()]})
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(f"{t}: {r['row']}" for t, r in res.items() if isinstance(r, dict)
                                                     and "row" in r) + "\n")


if __name__ == "__main__":
    main()
