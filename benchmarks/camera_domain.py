"""Issue 11: the raw networks' camera-domain bound (:mod:`deepmp_edge.planning.camera_domain`) on
training-domain frames: what the planner measures against the table (tilt, vertical offset), the
measurement's own error against each frame's true camera pose (the sample's meta), and the share
of frames the bound refuses (Wilson 95 %). Optionally (``--chain``) the planner's whole refusal
chain for a raw prediction on every frame (``bench.refusals.frame_verdict(raw=True)``).

Usage: ``python benchmarks/camera_domain.py DATASET_DIR [...] --out benchmarks/results/accuracy-camera-domain``
(each DATASET_DIR an ``rtp-rgbd`` folder made by ``dataset generate rtp-rgbd``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.refusals import chain_summary, frame_verdict
from deepmp_edge.core.camera import D435I
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.planning.camera_domain import TRAINING_CAMERA, camera_domain_reason
from deepmp_edge.planning.planner import Planner
from deepmp_edge.safety.scene import level_camera

Z = np.array([0.0, 0.0, 1.0])


def measure(root: Path, chain_planner=None) -> list[dict]:
    """Per frame of one dataset folder: measured and true tilt (deg) and offset (mm), the
    normal's measurement error (deg), and (with a planner) the raw chain's refusing stage."""
    info = json.loads((root / "dataset.json").read_text())
    ext = np.array(info["extrinsics"], float)
    out = []
    for mp in sorted((root / "meta").glob("*.json")):
        m = json.loads(mp.read_text())
        true = np.array(m["camera"]["true_extrinsics"], float)
        depth = read_depth(root / "depth" / f"{mp.stem}.npy", D435I)
        cam = level_camera(depth, D435I, ext)
        n_true = ext[:3, :3] @ true[:3, :3].T @ Z  # the table normal seen through the calibrated pose
        n_meas = (cam.extrinsics[:3, :3] @ ext[:3, :3].T).T @ Z  # the one the levelling rotation takes to z
        row = {"id": mp.stem, "tilt_deg": float(np.degrees(cam.tilt)),
               "tilt_true_deg": float(np.degrees(np.arccos(np.clip(n_true[2], -1, 1)))),
               "normal_error_deg": float(np.degrees(np.arccos(np.clip(n_true @ n_meas, -1, 1)))),
               "offset_mm": 1000 * float(cam.offset), "offset_true_mm": 1000 * float(true[2, 3] - ext[2, 3]),
               "refused": camera_domain_reason(cam.tilt, cam.offset) is not None}
        if chain_planner is not None:
            rgb = read_image(root / "color_img" / f"{mp.stem}.png", D435I)
            v = frame_verdict(chain_planner, rgb, depth, raw=True)
            row["stage"] = v.stage
        out.append(row)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="+")
    ap.add_argument("--chain", action="store_true", help="also the raw prediction's whole refusal chain per frame")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/accuracy-camera-domain"))
    args = ap.parse_args(argv)
    t0, load0 = time.perf_counter(), os.getloadavg()
    planner = Planner(threads=1) if args.chain else None
    sets = {}
    rows: list[dict] = []
    for root in args.data:
        r = measure(root, planner)
        seed = json.loads((root / "dataset.json").read_text()).get("seed")
        sets[str(root)] = {"seed": seed, "n": len(r)}
        rows += [dict(x, set=str(root)) for x in r]
    t = np.array([r["tilt_deg"] for r in rows])
    o = np.array([r["offset_mm"] for r in rows])
    err = np.array([r["normal_error_deg"] for r in rows])
    oerr = np.array([r["offset_mm"] - r["offset_true_mm"] for r in rows])
    k = int(sum(r["refused"] for r in rows))
    res = {"bound": {"max_tilt_deg": float(np.degrees(TRAINING_CAMERA.max_tilt)), "max_offset_mm": 1000 * TRAINING_CAMERA.max_offset,
                     "false_refusal_per_frame": TRAINING_CAMERA.false_refusal},
           "sets": sets, "n": len(rows), "refused": stats.proportion_ci(k, len(rows)),
           "refused_ids": [(r["set"], r["id"], round(r["tilt_deg"], 3), round(r["offset_mm"], 2)) for r in rows if r["refused"]],
           "tilt_deg": {"max": float(t.max()), "p99": float(np.quantile(t, 0.99)), "median": float(np.median(t))},
           "offset_mm": {"max_abs": float(np.abs(o).max()), "sd": float(o.std())},
           "normal_error_deg": {"rms": float(np.sqrt(np.mean(err ** 2))), "max": float(err.max())},
           "offset_error_mm": {"rms": float(np.sqrt(np.mean(oerr ** 2))), "max_abs": float(np.abs(oerr).max())}}
    if planner is not None:
        class V:  # chain_summary reads .stage and .parts/.gate_score only for the gate
            def __init__(self, st):
                self.stage, self.parts = st, np.zeros(3)

            @property
            def gate_score(self):
                return 0.0
        res["chain"] = chain_summary([V(r["stage"]) for r in rows])
        res["chain_refused_ids"] = [(r["set"], r["id"], r["stage"]) for r in rows if r["stage"]]
    res.update(wall_s=round(time.perf_counter() - t0, 1),
               load_avg={"start": [round(v, 2) for v in load0], "end": [round(v, 2) for v in os.getloadavg()]})
    args.out.with_suffix(".json").write_text(json.dumps({**res, "per_frame": rows}, indent=1) + "\n")

    def pct(c):
        return f"{100 * c['share']:.2f} % [{100 * c['lo']:.2f}, {100 * c['hi']:.2f}] ({c['k']}/{c['n']})"
    names = ", ".join(f"{p} (seed {s['seed']}, {s['n']})" for p, s in sets.items())
    md = ["# The raw networks' camera domain on fresh training-domain frames (issue 11)", "",
          f"Bound (`deepmp_edge/planning/camera_domain.py`, derived from `DOMAINS['train']`'s pose jitter, 0.2 deg and 1 mm sd "
          f"per axis, plus the measurement's error, for {TRAINING_CAMERA.false_refusal:g} false refusals per frame): measured "
          f"tilt <= {res['bound']['max_tilt_deg']:.3f} deg and |offset| <= {res['bound']['max_offset_mm']:.2f} mm.", "",
          f"Frames: {len(rows)} from {names}, "
          "never used in development. Wall "
          f"{res['wall_s']} s, load {res['load_avg']}.", "",
          "| measure | value |", "|---|---|",
          f"| refused by the camera-domain bound | {pct(res['refused'])} |",
          f"| measured tilt, median / p99 / max | {res['tilt_deg']['median']:.3f} / {res['tilt_deg']['p99']:.3f} / "
          f"{res['tilt_deg']['max']:.3f} deg |",
          f"| measured offset, sd / max abs | {res['offset_mm']['sd']:.2f} / {res['offset_mm']['max_abs']:.2f} mm |",
          f"| table normal's measurement error vs the true pose, RMS / max | {res['normal_error_deg']['rms']:.4f} / "
          f"{res['normal_error_deg']['max']:.4f} deg |",
          f"| offset's measurement error, RMS / max | {res['offset_error_mm']['rms']:.3f} / {res['offset_error_mm']['max_abs']:.3f} mm |"]
    if "chain" in res:
        ch = res["chain"]
        md += [f"| the raw prediction's whole refusal chain (perceive + camera domain) | {pct(ch['refused'])}: "
               + ", ".join(f"{s} {c['k']}" for s, c in ch["by_stage"].items()) + " |"]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
