"""Where the WPP9 end error comes from, and how low it can go (issue 11), torch-free.

Decomposes each method's final contact-position error (the paper's ED) in the frame of the
demonstrated wedge: *along* (radial, the wedge's length), *across* (its direction) and *height*,
plus the error at the start; and measures floors below which no model of the given inputs can go:

* ``re-demonstrated``: the simulator's teacher shows the same scene and path again (new draw of the
  end radius, direction, bow, indentation, elbow drift): end-to-end distance between two demos of
  one scene and path (the bench's "2nd demonstration" floor; the target differs between them).
* ``same target, pressed 3 mm``: the end is known from the target's surface point, pressed a
  constant 3 mm along the patch normal of the TRUE phantom (the demos press 2-4 mm): the floor of a
  model that knows exactly where the target is on the skin.
* ``nominal camera + true surface``: the target pixel back-projected through the calibrated
  (nominal) camera onto the true phantom surface, pressed 3 mm; ``... nipple-anchored``: the same,
  shifted by the nipple's back-projection error (the nipple's pixel and its contact, from the start
  posture, are network inputs): what the per-frame camera jitter leaves for a model that reads the
  phantom's shape perfectly.
* ``cubic LS on inputs``: a cubic least-squares regression of the end contact on the target pixel,
  the nipple pixel and the start contact (the inputs the models get, no image), fitted on the WPP9
  training split: a smooth function of the inputs, no network.

Usage: python benchmarks/wpp_headroom.py --runs runs/zoo-wpp3-s0 ... [--floor-scenes 24]
    [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import deepmp_edge  # noqa: F401  (sets the BLAS thread count first)
from deepmp_edge.bench.stats import bootstrap_ci
from deepmp_edge.core.camera import D435I, pixel_rays
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import CONTACT_FRAME, forward_kinematics
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.zoo import load_manifest
from deepmp_edge.sim import load_dataset
from deepmp_edge.sim.demonstrations import DemoError, wpp_demo
from deepmp_edge.sim.phantom import Phantom, patch_normal, surface_height
from deepmp_edge.sim.render import distort_pixels

sys.path.insert(0, str(Path(__file__).resolve().parent))
from wpp_seeds import baselines, run_onnx  # noqa: E402

PRESS = 0.003  # metres: the middle of the demos' 2-4 mm indentation
SMALL = D435I.scaled(256, 256)


def contact(q: np.ndarray) -> np.ndarray:
    """Contact positions (B, 3) of postures (B, 7)."""
    return forward_kinematics(np.asarray(q, float), CONTACT_FRAME)[0]


def decompose(p_hat: np.ndarray, p: np.ndarray, p0: np.ndarray) -> dict[str, np.ndarray]:
    """Error components (mm) in the wedge's frame: along the demo's start->end direction (table plane),
    across it, height, and the total; (B, 3) each input."""
    u = (p - p0)[:, :2]
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    perp = np.column_stack([-u[:, 1], u[:, 0]])
    e = 1000 * (p_hat - p)
    return {"along": (e[:, :2] * u).sum(1), "across": (e[:, :2] * perp).sum(1), "height": e[:, 2],
            "total": np.linalg.norm(e, axis=1)}


def undistort(uv: np.ndarray, distortion) -> np.ndarray:
    """Pinhole pixels of distorted pixels (P, 2) (fixed-point inverse of :func:`distort_pixels`)."""
    und = np.asarray(uv, float).copy()
    for _ in range(20):
        und = und - (distort_pixels(und, SMALL, tuple(distortion)) - uv)
    return und


def ray_surface(ph: Phantom, ext: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Where the ray of 256x256 pixel ``uv`` (2,) of a camera at ``ext`` (base <- camera) meets the
    phantom's (or table's) top surface, (3,) (bisection on the ray parameter)."""
    x, y = pixel_rays(uv[0], uv[1], SMALL)
    c = ext[:3, 3]
    d = ext[:3, :3] @ np.array([float(x), float(y), 1.0])
    lo, hi = 0.0, 2.0 * c[2] / max(-d[2], 1e-6)

    def above(t: float) -> bool:
        p = c + t * d
        return p[2] > float(surface_height(ph, np.asarray(p[0]), np.asarray(p[1])))

    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if above(mid) else (lo, mid)
    return c + lo * d


def pressed(ph: Phantom, s: np.ndarray) -> np.ndarray:
    """The contact PRESS metres into the skin at surface point ``s`` (3,), along the patch normal."""
    return s - PRESS * patch_normal(ph, np.asarray(s[0]), np.asarray(s[1]))


def geometric_floors(ds, idx: np.ndarray, p_end: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample end errors (mm) of the geometric oracles (module docstring)."""
    out = {k: [] for k in ("same target, pressed 3 mm", "nominal camera + true surface",
                           "nominal camera + true surface, nipple-anchored")}
    for j, i in enumerate(idx):
        m = ds.meta[i]
        ph = Phantom.from_dict(m["phantom"])
        ext = np.asarray(m["extrinsics"], float)
        dist = m["camera"]["distortion"]
        out["same target, pressed 3 mm"].append(pressed(ph, np.asarray(m["target"], float)))
        s_t = ray_surface(ph, ext, undistort(np.array([m["target_pixel_256"]]), dist)[0])
        out["nominal camera + true surface"].append(pressed(ph, s_t))
        s_n = ray_surface(ph, ext, undistort(np.array([m["nipple_pixel_256"]]), dist)[0])
        shift = np.asarray(m["nipple"], float) - s_n
        s_a = s_t + shift
        s_a[2] = float(surface_height(ph, np.asarray(s_a[0]), np.asarray(s_a[1])))
        out["nominal camera + true surface, nipple-anchored"].append(pressed(ph, s_a))
    return {k: 1000 * np.linalg.norm(np.array(v) - p_end, axis=1) for k, v in out.items()}


def _cubic(x: np.ndarray) -> np.ndarray:
    """Cubic polynomial features of standardised inputs (B, D) -> (B, F)."""
    cols = [np.ones(len(x))]
    d = x.shape[1]
    for a in range(d):
        cols.append(x[:, a])
        for b in range(a, d):
            cols.append(x[:, a] * x[:, b])
            for c in range(b, d):
                cols.append(x[:, a] * x[:, b] * x[:, c])
    return np.column_stack(cols)


def ls_inputs(ds) -> np.ndarray:
    """(B, 7): target pixel, nipple pixel, start contact (m)."""
    tp = np.array([m["target_pixel_256"] for m in ds.meta], float)
    npx = np.array([m["nipple_pixel_256"] for m in ds.meta], float)
    p0 = contact(np.stack([t[0] for t in ds.trajectories]))
    return np.column_stack([tp, npx, p0])


def redemonstrated(ds, idx: np.ndarray, n_scenes: int, seed: int = 90417) -> dict:
    """Two fresh demonstrations of each of ``n_scenes`` samples' scenes (phantom + path): their end
    distance (mm), and each demo's end against its own target pressed 3 mm."""
    rng = np.random.default_rng(seed)
    pick = idx[np.linspace(0, len(idx) - 1, n_scenes).round().astype(int)]
    pair, own = [], []
    for i in pick:
        m = ds.meta[i]
        ph = Phantom.from_dict(m["phantom"])
        ends = []
        for _ in range(2):
            try:
                demo = wpp_demo(ph, int(m["path"]), rng)
            except DemoError:
                continue
            ends.append(contact(demo.q[-1][None])[0])
            own.append(1000 * np.linalg.norm(ends[-1] - pressed(ph, np.asarray(demo.target, float))))
        if len(ends) == 2:
            pair.append(1000 * np.linalg.norm(ends[0] - ends[1]))
    return {"pair_mm": np.array(pair), "own_target_mm": np.array(own), "n_scenes": int(len(pick))}


def _stat(v: np.ndarray) -> str:
    c = bootstrap_ci(v)
    return f"{c['mean']:.1f} [{c['lo']:.1f}, {c['hi']:.1f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="*", type=Path, default=[], help="run zoos whose cnn-wpp / cnn_residual-wpp are decomposed")
    ap.add_argument("--models", default="cnn-wpp", help="comma-separated model ids of the run zoos")
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--floor-scenes", type=int, default=24)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args()

    cfg = ProMPConfig.for_task("wpp")
    train = load_dataset(args.data / "wpp", cfg, load_depth=False)
    split = make_split("WPP9", np.asarray(train.groups).astype(str), np.asarray(train.paths), 0)
    held = load_dataset(args.data / "heldout" / "wpp", cfg, load_depth=False)
    x_tr = ls_inputs(train)[split.train]
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-12
    y_tr = contact(np.stack([train.trajectories[i][-1] for i in split.train]))
    coef, *_ = np.linalg.lstsq(_cubic((x_tr - mu) / sd), y_tr, rcond=None)
    wanted = set(args.models.split(","))
    md = ["# WPP9 end error: where it comes from and how low it can go", "", __doc__.split("\n\n")[1].replace("\n", " "), "",
          "Components in mm: mean (bias) and RMS of the signed along / across / height errors; total = the paper's ED "
          "(mean [95% bootstrap CI]). Start = the contact distance at t = 0.", ""]
    results: dict = {"sets": {}}
    for sname, (ds, idx) in {"test": (train, split.test), "heldout": (held, np.arange(len(held.ids)))}.items():
        truth = ds.resampled[idx]
        p_end, p0 = contact(truth[:, -1]), contact(truth[:, 0])
        preds: dict[str, np.ndarray] = {}
        for run in args.runs:
            for mid, card in load_manifest(run, check_signature=False)["models"].items():
                if card["task"] == "wpp" and mid in wanted:
                    arch = card["training"].get("architecture", "paper")
                    label = mid if arch == "paper" else f"{mid} ({arch})"
                    preds[f"{label} seed {card['training']['seed']}"] = run_onnx(run / card["file"], card, ds, idx)
        base = baselines(train, split.train, ds, idx, cfg)
        preds["target-pixel lookup"] = base["target-pixel lookup"]
        preds["per-cell mean"] = base["per-cell mean"]
        rows, sres = [], {}
        for name, traj in preds.items():
            comp = decompose(contact(traj[:, -1]), p_end, p0)
            start = 1000 * np.linalg.norm(contact(traj[:, 0]) - p0, axis=1)
            sres[name] = {k: {"mean": float(v.mean()), "rms": float(np.sqrt((v ** 2).mean()))} for k, v in comp.items()}
            sres[name]["start_mm"] = float(start.mean())
            sq = {k: float((comp[k] ** 2).mean()) for k in ("along", "across", "height")}
            tot = sum(sq.values())
            rows.append(f"| {name} | {_stat(comp['total'])} | " + " | ".join(
                f"{comp[k].mean():+.1f} / {np.sqrt(sq[k]):.1f} ({100 * sq[k] / tot:.0f} %)" for k in ("along", "across", "height"))
                + f" | {start.mean():.1f} |")
        x = ls_inputs(ds)[idx]
        ls_end = _cubic((x - mu) / sd) @ coef
        floors = geometric_floors(ds, idx, p_end)
        floors["cubic LS on inputs (no image)"] = 1000 * np.linalg.norm(ls_end - p_end, axis=1)
        lsc = decompose(ls_end, p_end, p0)
        rows.append(f"| cubic LS on inputs (end point only) | {_stat(lsc['total'])} | " + " | ".join(
            f"{lsc[k].mean():+.1f} / {np.sqrt((lsc[k] ** 2).mean()):.1f} (-)" for k in ("along", "across", "height")) + " | - |")
        sres["floors"] = {k: bootstrap_ci(v) for k, v in floors.items()}
        md += [f"## {sname} ({len(idx)} samples)", "",
               "| method | ED mm [95% CI] | along: bias / RMS (share of MSE) | across | height | start mm |",
               "|---|---|---|---|---|---|", *rows, "", "Floors and oracles (end error, mm [95% CI]):", "",
               "| oracle | ED mm [95% CI] | p50 |", "|---|---|---|"]
        md += [f"| {k} | {_stat(v)} | {np.median(v):.1f} |" for k, v in floors.items()]
        md.append("")
        results["sets"][sname] = sres
    red = redemonstrated(held, np.arange(len(held.ids)), args.floor_scenes) if args.floor_scenes > 0 else None
    if red is None:
        md.append("(re-demonstrated scenes skipped: --floor-scenes 0)")
    else:
        _redemo_md(red, md, results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "wpp-headroom.json").write_text(json.dumps(results, indent=1))
    (args.out / "wpp-headroom.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def _redemo_md(red: dict, md: list, results: dict) -> None:
    results["redemonstrated"] = {"pair_mm": bootstrap_ci(red["pair_mm"]), "own_target_mm": bootstrap_ci(red["own_target_mm"]),
                                 "n_pairs": int(len(red["pair_mm"]))}
    md += ["## Re-demonstrated scenes (simulator, held-out phantoms)", "",
           f"{len(red['pair_mm'])} scenes (phantom + path of held-out samples), two fresh demonstrations each:", "",
           f"- end to end between the two demos: {_stat(red['pair_mm'])} mm (p50 {np.median(red['pair_mm']):.1f}); "
           f"a predictor of the scene's mean end is off by about this / sqrt(2) = {red['pair_mm'].mean() / np.sqrt(2):.1f} mm",
           f"- each demo's end against its own target pressed 3 mm: {_stat(red['own_target_mm'])} mm "
           f"(p50 {np.median(red['own_target_mm']):.1f}): the floor once the target is given", ""]


if __name__ == "__main__":
    main()
