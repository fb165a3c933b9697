"""Issue 11, the alternative to refusing a tilted camera (experiment, not in the product): warp the
image by the planner's levelling rotation before the raw network.

The levelling (:func:`deepmp_edge.safety.scene.level_camera`) rotates the calibrated camera about
its centre by ``rot`` (base frame) so that the table is level. A rotation about the camera centre is
an exact image homography: a ray ``d`` of the real camera is ``R_nom^T rot R_nom d`` in the
calibrated camera, so ``H = K R_nom^T rot R_nom K^-1`` maps real pixels to calibrated ones (lens
distortion ignored; a sideways shift of the camera is not a rotation and stays). Each frame is
warped with ``H`` (bilinear, edges replicated) and every listed RTP model is run on the raw and the
warped image; the end error is against the sample's demonstration (AveED, bootstrap 95 %), with a
paired test warped - raw per set.

Usage: ``python benchmarks/camera_warp.py RTP_DIR [...] --out benchmarks/results/accuracy-camera-warp``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from deepmp_edge.bench.methods import run_model
from deepmp_edge.bench.eval_set import build_eval_set
from deepmp_edge.bench.stats import bootstrap_ci, paired_test
from deepmp_edge.core.camera import D435I
from deepmp_edge.core.metrics import end_distances_mm
from deepmp_edge.core.preprocess import resize_image
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import Split
from deepmp_edge.io.inputs import read_depth
from deepmp_edge.io.zoo import ZOO_DIR, load_model
from deepmp_edge.safety.scene import level_camera
from deepmp_edge.sim import load_dataset

MODELS = ("cnn_residual-rtp", "cnn-rtp", "ddmp-rtp")
K = np.array([[D435I.fx, 0.0, D435I.cx], [0.0, D435I.fy, D435I.cy], [0.0, 0.0, 1.0]])


def levelled_image(rgb: np.ndarray, depth: np.ndarray, ext: np.ndarray) -> tuple[np.ndarray, float]:
    """The frame as the calibrated camera would have seen it (H, W, 3) uint8, and the tilt (deg)."""
    c = level_camera(depth, D435I, ext)
    rot = c.extrinsics[:3, :3] @ ext[:3, :3].T  # the levelling rotation, base frame
    h = K @ (ext[:3, :3].T @ rot @ ext[:3, :3]) @ np.linalg.inv(K)  # real pixel -> calibrated pixel
    w = cv2.warpPerspective(rgb, h, (rgb.shape[1], rgb.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return w, float(np.degrees(c.tilt))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="+")
    ap.add_argument("--accuracy", type=Path, default=Path("benchmarks/results/accuracy.json"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/accuracy-camera-warp"))
    args = ap.parse_args(argv)
    t0, load0 = time.perf_counter(), os.getloadavg()
    acc = json.loads(args.accuracy.read_text())
    ind = next(e for e in acc["evaluations"] if e["task"] == "rtp")["methods"]
    models = {m: load_model(m, ZOO_DIR, threads=1) for m in MODELS}
    res: dict = {"sets": {}}
    md_rows = []
    for root in args.data:
        cfg = ProMPConfig.from_dict(models[MODELS[0]].card["promp"])
        ds = load_dataset(root, cfg, load_depth=False)
        ev = build_eval_set(ds, "rtp", Split("all", 0, np.zeros(0, int), np.zeros(0, int), np.arange(len(ds))), cfg)
        ext = np.array(ds.info["extrinsics"], float)
        warped, tilts = [], []
        for i, rgb in zip(ev.ids, ev.rgb):
            w, t = levelled_image(rgb, read_depth(Path(root) / "depth" / f"{i}.npy", D435I), ext)
            warped.append(resize_image(w))
            tilts.append(t)
        ev_w = dataclasses.replace(ev, images256=np.stack(warped))
        calib = (ds.meta[0] or {}).get("domain_params", {})
        entry = {"seed": ds.info.get("seed"), "domain": ds.info.get("domain"), "n": len(ev),
                 "calib_rot_deg": calib.get("calib_rot_deg"), "calib_trans_mm": 1000 * float(calib.get("calib_trans", 0.0)),
                 "tilt_deg_median": float(np.median(tilts)), "models": {}}
        for m, zm in models.items():
            raw = end_distances_mm(run_model(zm, ev).trajectory, ev.truth)
            lev = end_distances_mm(run_model(zm, ev_w).trajectory, ev.truth)
            two_x = 2 * ind[m]["metrics"]["overall"]["ave_ed_mm"]
            e = {"raw": bootstrap_ci(raw), "warped": bootstrap_ci(lev), "warped_minus_raw": paired_test(lev, raw),
                 "two_x_in_domain": two_x}
            entry["models"][m] = e
            c = e["warped_minus_raw"]
            md_rows.append(f"| {entry['seed']} ({entry['domain']}) | {entry['calib_rot_deg'] or 0:.2f} / {entry['calib_trans_mm']:.1f} | "
                           f"{entry['tilt_deg_median']:.2f} | {m} | {_ci(e['raw'])} | {_ci(e['warped'])} | "
                           f"{c['mean_diff']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}] | {two_x:.1f} |")
            print(md_rows[-1], flush=True)
        res["sets"][str(root)] = entry
    res.update(wall_s=round(time.perf_counter() - t0, 1),
               load_avg={"start": [round(v, 2) for v in load0], "end": [round(v, 2) for v in os.getloadavg()]})
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    md = ["# Warping the image by the levelling rotation before the raw network (issue 11, experiment)", "",
          __doc__.split("\n\n")[1].replace("\n", " "), "",
          f"Wall {res['wall_s']} s, load {res['load_avg']}. 2x in-domain: twice the model's AveED on the RTP test split "
          f"(`{args.accuracy}`).", "",
          "| set (domain) | calibration error deg / mm | measured tilt deg (median) | model | AveED raw mm [95% CI] | "
          "AveED warped mm [95% CI] | warped - raw, paired [95% CI] | 2x in-domain |",
          "|---|---|---|---|---|---|---|---|", *md_rows]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")


def _ci(c: dict) -> str:
    return f"{c['mean']:.1f} [{c['lo']:.1f}, {c['hi']:.1f}]"


if __name__ == "__main__":
    main()
