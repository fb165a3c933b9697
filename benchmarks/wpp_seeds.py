"""WPP9 accuracy of every training seed beside the trivial baselines (issue 11), torch-free.

A smaller, scoped stand-in for the full ``bench accuracy`` run (which also runs the safety stage,
the classical pipeline and the shift domain and does not fit the shared 2-core machine this
session): the raw networks only, the paper's AveED (final contact-position error, mm), the
joint-space AveMSE, and the planner's quantity, the motion error (the model's own start-to-end
finger displacement against the demonstration's, in the table plane, mm; the planner refuses a
wedge beyond 120 mm).

Evaluation sets:

* ``heldout``: ``data/heldout/wpp`` (generator seed 2027; never used to train, select or tune);
  the same four phantom configurations and seven paths as training.
* ``test``: the WPP9 test split (split seed 0) of ``data/wpp`` (the split the cards report).

Baselines, fitted on the WPP9 training split of ``data/wpp``: stay at the start; the per-cell
mean (configuration x path); the target-pixel lookup (the training demo with the nearest target
pixel). Every figure has a bootstrap 95% CI over samples; mean ± sd is over training seeds;
paired tests (:func:`deepmp_edge.bench.stats.paired_test`) compare each seed with each baseline
and the residual head with the plain one, seed by seed, on the same samples.

Usage: python benchmarks/wpp_seeds.py --runs runs/zoo-wpp3-s0 runs/zoo-wpp3-s1 ... \
    [--old zoo] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import deepmp_edge  # noqa: F401  (sets the BLAS thread count first)
from deepmp_edge.bench.stats import bootstrap_ci, paired_test
from deepmp_edge.core.metrics import end_distances_mm, squared_errors
from deepmp_edge.core.preprocess import NIPPLE_ENCODINGS, image_tensor, resize_image, target_encoding_of, target_tensor
from deepmp_edge.core.promp import ProMPConfig, weights_to_trajectory
from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.zoo import load_manifest
from deepmp_edge.sim import load_dataset


def motion_error_mm(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-sample |(p(T) - p(0)) - (p*(T) - p*(0))| in the table plane, mm; (B, T, 7) each."""
    ends = lambda t: forward_kinematics(t[:, [0, -1]].reshape(-1, 7))[0].reshape(-1, 2, 3)  # noqa: E731
    a, b = ends(pred), ends(truth)
    return 1000 * np.linalg.norm(((a[:, 1] - a[:, 0]) - (b[:, 1] - b[:, 0]))[:, :2], axis=1)


def run_onnx(path: Path, card: dict, ds, idx: np.ndarray, chunk: int = 32) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    enc = target_encoding_of(card)
    out = []
    for s in range(0, len(idx), chunk):
        ii = idx[s : s + chunk]
        feeds = {"image": image_tensor(np.stack([resize_image(ds.images[i]) for i in ii]))}
        if "target" in names:
            nip = np.array([ds.meta[i]["nipple_pixel_256"] for i in ii], float) if enc in NIPPLE_ENCODINGS else None
            feeds["target"] = target_tensor(ds.targets[ii], enc, nip)
        if "start" in names:
            feeds["start"] = np.stack([ds.trajectories[i][0] for i in ii]).astype(np.float32)
        res = sess.run(None, feeds)
        out.append(np.asarray(res[[o.name for o in sess.get_outputs()].index("trajectory")], float))
    return np.concatenate(out)


def baselines(train, tr: np.ndarray, ds, idx: np.ndarray, cfg: ProMPConfig) -> dict[str, np.ndarray]:
    w_tr = train.weights[tr]
    starts = np.stack([ds.trajectories[i][0] for i in idx])
    out = {"stay at the start": np.repeat(starts[:, None, :], cfg.n_samples, axis=1)}
    key = lambda d, i: (str(d.groups[i]), int(d.paths[i]))  # noqa: E731
    cells: dict = {}
    for j, i in enumerate(tr):
        cells.setdefault(key(train, i), []).append(j)
    w = np.stack([w_tr[cells[key(ds, i)]].mean(axis=0) if key(ds, i) in cells else w_tr.mean(axis=0) for i in idx])
    out["per-cell mean"] = weights_to_trajectory(w, cfg)
    uv_tr = np.asarray(train.targets, float)[tr]
    uv = np.asarray(ds.targets, float)[idx]
    nn = ((uv[:, None] - uv_tr[None]) ** 2).sum(-1).argmin(axis=1)
    out["target-pixel lookup"] = weights_to_trajectory(w_tr[nn], cfg)
    return out


def ci_text(c: dict, d: int = 1) -> str:
    return f"{c['mean']:.{d}f} [{c['lo']:.{d}f}, {c['hi']:.{d}f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="run zoos, one per training seed")
    ap.add_argument("--old", type=Path, default=None, help="a zoo whose WPP models are reported beside, as '(zoo before)'")
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args()

    cfg = ProMPConfig.for_task("wpp")
    train = load_dataset(args.data / "wpp", cfg, load_depth=False)
    split = make_split("WPP9", np.asarray(train.groups).astype(str), np.asarray(train.paths), 0)
    held = load_dataset(args.data / "heldout" / "wpp", cfg, load_depth=False)
    sets = {"heldout": (held, np.arange(len(held.ids))), "test": (train, split.test)}
    results: dict = {"sets": {}, "runs": [str(r) for r in args.runs], "old": None if args.old is None else str(args.old)}
    md = ["# WPP9 accuracy by training seed, beside the trivial baselines", "", __doc__.split("\n\n")[1].replace("\n", " "), ""]
    for sname, (ds, idx) in sets.items():
        truth = ds.resampled[idx]
        per: dict[str, dict[str, np.ndarray]] = {}
        methods: dict[str, list[str]] = {}
        for run in args.runs:
            man = load_manifest(run, check_signature=False)["models"]
            for mid, card in man.items():
                if card["task"] != "wpp":
                    continue
                arch = card["training"].get("architecture", "paper")
                label = mid if arch == "paper" else f"{mid} ({arch})"
                name = f"{label} seed {card['training']['seed']}"
                per[name] = {"traj": run_onnx(run / card["file"], card, ds, idx)}
                methods.setdefault(label, []).append(name)
        if args.old is not None:
            for mid, card in load_manifest(args.old, check_signature=False)["models"].items():
                if card["task"] == "wpp":
                    per[f"{mid} (zoo before)"] = {"traj": run_onnx(args.old / card["file"], card, ds, idx)}
        base = baselines(train, split.train, ds, idx, cfg)
        for b, t in base.items():
            per[b] = {"traj": t}
        for v in per.values():
            v["ed"] = end_distances_mm(v["traj"], truth)
            v["mse"] = squared_errors(v["traj"], truth)
            v["motion"] = motion_error_mm(v["traj"], truth)
        rows, stats = [], {}
        for name, v in per.items():
            st = {k: bootstrap_ci(v[k]) for k in ("ed", "mse", "motion")}
            st["ed_p50"] = float(np.median(v["ed"]))
            st["motion_over_120mm"] = float(np.mean(v["motion"] > 120))
            stats[name] = st
            rows.append(f"| {name} | {ci_text(st['ed'])} | {st['ed_p50']:.1f} | {ci_text(st['mse'], 4)} | {ci_text(st['motion'])} | "
                        f"{st['motion_over_120mm']:.3f} |")
        seeds = {}
        for mid, names in methods.items():
            eds = np.array([stats[n]["ed"]["mean"] for n in names])
            seeds[mid] = {"n_seeds": len(names), "ave_ed_mean": float(eds.mean()), "ave_ed_sd": float(eds.std(ddof=1)) if len(eds) > 1 else None,
                          "motion_mean": float(np.mean([stats[n]["motion"]["mean"] for n in names]))}
        claims = []
        for mid, names in methods.items():
            for n in names:
                for b in base:
                    for metric in ("ed", "motion"):
                        claims.append({"a": n, "b": b, "metric": metric, **paired_test(per[n][metric], per[b][metric])})
        if "cnn_residual-wpp" in methods and "cnn-wpp" in methods:
            for a, b in zip(sorted(methods["cnn_residual-wpp"]), sorted(methods["cnn-wpp"])):
                claims.append({"a": a, "b": b, "metric": "ed", **paired_test(per[a]["ed"], per[b]["ed"])})
        for label in methods:  # another architecture of a head against the paper's, seed by seed
            base_label = label.split(" (")[0]
            if label != base_label and base_label in methods:
                for a, b in zip(sorted(methods[label]), sorted(methods[base_label])):
                    for metric in ("ed", "motion"):
                        claims.append({"a": a, "b": b, "metric": metric, **paired_test(per[a][metric], per[b][metric])})
        results["sets"][sname] = {"n": int(len(idx)), "methods": stats, "seeds": seeds, "claims": claims}
        md += [f"## {sname} ({len(idx)} samples)", "",
               "| method | AveED mm [95% CI] | ED p50 mm | AveMSE rad² [95% CI] | motion error mm [95% CI] | share > 120 mm |",
               "|---|---|---|---|---|---|", *rows, "",
               "Over training seeds (mean ± sd of the seeds' AveED):", ""]
        md += [f"- {mid}: {s['ave_ed_mean']:.1f} ± {s['ave_ed_sd'] if s['ave_ed_sd'] is None else round(s['ave_ed_sd'], 1)} mm "
               f"({s['n_seeds']} seeds); motion error {s['motion_mean']:.1f} mm" for mid, s in seeds.items()]
        md += ["", "Paired tests (A - B per sample, bootstrap 95% CI, sign-flip p):", "",
               "| A | B | metric | mean diff | 95% CI | p | verdict |", "|---|---|---|---|---|---|---|"]
        md += [f"| {c['a']} | {c['b']} | {c['metric']} | {c['mean_diff']:+.1f} | [{c['lo']:+.1f}, {c['hi']:+.1f}] | {c['p']:.4f} | {c['verdict']} |"
               for c in claims]
        md.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "accuracy-wpp-seeds.json").write_text(json.dumps(results, indent=1))
    (args.out / "accuracy-wpp-seeds.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
