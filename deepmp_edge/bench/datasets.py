"""Generation time of the full simulated datasets (paper sizes), printed, never asserted.

Targets (issue 3): RTP-RGBD (545 samples) under 2 minutes and WPP (868) under 3 minutes on
2 cores. Usage: ``python -m deepmp_edge.bench.datasets [--kinds rtp-rgbd wpp rtp-rgb] [--keep DIR]``

``--estimate N`` instead generates N samples in one process and prints the CPU time per sample
and the paper-size estimate on 2 cores (CPU time / 2): a number that does not depend on what
else the machine runs (wall times on a shared machine do).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from deepmp_edge.core.robot import load_panda
from deepmp_edge.sim import PAPER_SIZES, generate

TARGET_S = {"rtp-rgbd": 120.0, "wpp": 180.0, "rtp-rgb": None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--kinds", nargs="+", default=["rtp-rgbd", "wpp"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="write the datasets here instead of a temp dir")
    ap.add_argument("--estimate", type=int, default=0, help="N samples in-process: CPU time per sample and the estimate")
    ap.add_argument("--domain", default="train")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="deepmp-bench-"))
    if args.estimate:
        load_panda()  # the one-off URDF load is not per-sample work
        try:
            for kind in args.kinds:
                c0, t0 = time.process_time(), time.perf_counter()
                generate(kind, root / kind, seed=args.seed, samples=args.estimate, overwrite=True, workers=1,
                         domain=args.domain)
                cpu = (time.process_time() - c0) / args.estimate
                wall = (time.perf_counter() - t0) / args.estimate
                est = PAPER_SIZES[kind] * cpu / 2.0
                target = TARGET_S[kind]
                verdict = "" if target is None else (" (target < %.0f s: %s)" % (target, "met" if est < target else "MISSED"))
                print(f"{kind:<9} {args.domain}: {1e3 * cpu:6.1f} ms CPU/sample ({1e3 * wall:6.1f} ms wall); "
                      f"{PAPER_SIZES[kind]} samples on 2 cores ~ {est:6.1f} s{verdict}")
        finally:
            if args.keep is None:
                shutil.rmtree(root, ignore_errors=True)
        return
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
