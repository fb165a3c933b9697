"""Generation time of the full simulated datasets (paper sizes), printed, never asserted.

Targets (issue 3): RTP-RGBD (545 samples) under 2 minutes and WPP (868) under 3 minutes on
2 cores. Usage: ``python -m deepmp_edge.bench.datasets [--kinds rtp-rgbd wpp rtp-rgb] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

TARGET_S = {"rtp-rgbd": 120.0, "wpp": 180.0, "rtp-rgb": None}


def main() -> None:
    from deepmp_edge.sim import generate

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--kinds", nargs="+", default=["rtp-rgbd", "wpp"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="write the datasets here instead of a temp dir")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="deepmp-bench-"))
    try:
        for kind in args.kinds:
            t0 = time.perf_counter()
            out = generate(kind, root / kind, seed=args.seed, overwrite=True)
            dt = time.perf_counter() - t0
            info = json.loads((out / "dataset.json").read_text())
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
            target = TARGET_S[kind]
            verdict = "" if target is None else (" (target < %.0f s: %s)" % (target, "met" if dt < target else "MISSED"))
            print(f"{kind:<9} {info['n_samples']:>4} samples  {dt:7.1f} s  {1e3 * dt / info['n_samples']:6.1f} ms/sample"
                  f"  {size:7.1f} MB{verdict}")
            print(f"          counts {info['counts']}")
            print(f"          trajectory length {info['trajectory_length']}  contact error (m) {info['contact_error_m']}")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
