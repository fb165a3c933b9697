"""Issue 11: every RTP zoo model on fresh held-out-domain sets behind the planner's full refusal chain
(``bench accuracy``'s held-out-domain rows, :func:`deepmp_edge.bench.ood.shift_domain`), without
rerunning the whole accuracy benchmark: the in-domain AveED of each model comes from
``benchmarks/results/accuracy.json`` (its RTP test split).

Usage: ``python benchmarks/shift_chain.py SHIFT_DIR [SHIFT_DIR ...] --out benchmarks/results/accuracy-shift``
(each SHIFT_DIR holds an ``rtp-rgbd/`` made by ``dataset generate rtp-rgbd --domain shift``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from deepmp_edge.bench.accuracy import AccuracyOptions, select_models
from deepmp_edge.bench.accuracy_report import _ood_markdown
from deepmp_edge.bench.ood import shift_domain
from deepmp_edge.bench.tables import zoo_cards
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.io.zoo import ZOO_DIR


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("shift", type=Path, nargs="+")
    ap.add_argument("--accuracy", type=Path, default=Path("benchmarks/results/accuracy.json"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/accuracy-shift"))
    args = ap.parse_args(argv)
    t0, load0 = time.perf_counter(), os.getloadavg()
    notes: list[str] = []
    manifest = zoo_cards(ZOO_DIR, notes)
    opts = AccuracyOptions(shift_root=os.pathsep.join(str(p) for p in args.shift), shift_samples={"rtp": 40, "wpp": 0}, threads=1)
    mids = select_models(manifest, opts)[0]["rtp"]
    acc = json.loads(args.accuracy.read_text())
    ev = next(e for e in acc["evaluations"] if e["task"] == "rtp")
    cfg = ProMPConfig.from_dict(manifest[mids[0]]["promp"])
    res = shift_domain(ZOO_DIR, Path("data"), manifest, mids, "rtp", cfg, ev["methods"], opts, print)
    res.update({"in_domain_from": str(args.accuracy), "wall_s": round(time.perf_counter() - t0, 1),
                "load_avg": {"start": [round(v, 2) for v in load0], "end": [round(v, 2) for v in os.getloadavg()]}})
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    md = ["# Held-out domain behind the planner's refusal chain (RTP)", "",
          f"In-domain AveED per model: `{args.accuracy}` (RTP test split). Wall {res['wall_s']} s, load {res['load_avg']}.", "",
          *_ood_markdown({"shift": res})]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
