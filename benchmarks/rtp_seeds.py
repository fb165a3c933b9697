"""RTP raw-network accuracy of every training seed beside the trivial baselines and the classical
pipeline (issue 11), torch-free. The sibling of ``benchmarks/wpp_seeds.py``.

The raw networks only (the paper's setting: the ONNX graph's trajectory from the image, no
conditioning on the measurement, no safety stage): the paper's AveED (final contact-position
error, mm) with its p50 and p95, and the joint-space AveMSE.

Evaluation sets:

* ``heldout``: ``data/heldout/rtp-rgbd`` (its own generator seed; never used to train, select or tune).
* ``test``: the random test split (split seed 0) of ``data/rtp-rgbd`` (the split the cards report).

Baselines, fitted on the random training split of ``data/rtp-rgbd``: the mean ProMP (one motion for
every scene), the per-region mean (regions A-D), stay at HOME; the classical pipeline (detect the
nipple in RGB-D, back-project, IK, minimum-jerk motion) with the nominal (calibrated) camera pose
and with each frame's exact pose. Every figure has a bootstrap 95% CI over samples; mean ± sd is
over training seeds; paired tests (:func:`deepmp_edge.bench.stats.paired_test`) compare each seed
with each baseline, the classical pipeline and, seed by seed, the new models with the zoo's, and the
residual head with the plain one of the same architecture (the paper's RTP claim: seed by seed and
on the per-sample error averaged over the seeds).

Usage: python benchmarks/rtp_seeds.py --runs runs/zoo-a runs/zoo-b ... [--old zoo] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

import deepmp_edge  # noqa: F401  (sets the BLAS thread count first)
from deepmp_edge.bench import methods as mt
from deepmp_edge.bench.eval_set import EvalSet, build_eval_set
from deepmp_edge.bench.stats import bootstrap_ci, paired_test
from deepmp_edge.core.metrics import end_distances_mm, squared_errors
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import Split, make_split
from deepmp_edge.io.zoo import ZooModel, load_manifest
from deepmp_edge.sim import load_dataset

NAME = "accuracy-rtp-seeds"
#: The image-only heads compared here (fc and pointnet are not retrained this round).
MODELS = ("cnn_residual", "cnn", "ddmp")


def heldout_set(held, train_ev: EvalSet, cfg: ProMPConfig) -> EvalSet:
    """Every sample of ``held`` as an EvalSet whose training side is ``train_ev``'s."""
    n = len(held.ids)
    split = Split("all", 0, np.zeros(0, int), np.zeros(0, int), np.arange(n))
    ev = build_eval_set(held, "rtp", split, cfg)
    return dataclasses.replace(ev, train_weights=train_ev.train_weights, train_images256=train_ev.train_images256,
                               train_groups=train_ev.train_groups)


def model_runs(runs: list[Path], old: Path | None) -> list[tuple[str, str, ZooModel]]:
    """(row name, model id, session) of every RTP model of :data:`MODELS` in the run zoos (and in ``old``)."""
    out = []
    for run in runs:
        for mid, card in load_manifest(run, check_signature=False)["models"].items():
            if card["task"] == "rtp" and card["model"] in MODELS:
                arch = card["training"].get("architecture", "paper")
                out.append((f"{mid} {arch} seed {card['training']['seed']}", mid, ZooModel(mid, card, Path(run) / card["file"])))
    if old is not None:
        for mid, card in load_manifest(old, check_signature=False)["models"].items():
            if card["task"] == "rtp" and card["model"] in MODELS:
                out.append((f"{mid} (zoo before)", mid, ZooModel(mid, card, Path(old) / card["file"])))
    return out


def ci_text(c: dict, d: int = 1) -> str:
    return "n/a" if c["mean"] is None else f"{c['mean']:.{d}f} [{c['lo']:.{d}f}, {c['hi']:.{d}f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="run zoos, one per training seed")
    ap.add_argument("--old", type=Path, default=None, help="a zoo whose RTP models (of MODELS) are reported beside, as '(zoo before)'")
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--no-classical", action="store_true", help="skip the classical pipeline (slow)")
    args = ap.parse_args()

    cfg = ProMPConfig.for_task("rtp")
    train = load_dataset(args.data / "rtp-rgbd", cfg)
    split = make_split("random", np.asarray(train.groups).astype(str), None, 0)
    test_ev = build_eval_set(train, "rtp", split, cfg)
    held = load_dataset(args.data / "heldout" / "rtp-rgbd", cfg)
    sets = {"heldout": heldout_set(held, test_ev, cfg), "test": test_ev}
    models = model_runs(args.runs, args.old)
    results: dict = {"sets": {}, "runs": [str(r) for r in args.runs], "old": None if args.old is None else str(args.old)}
    md = [f"# RTP raw-network accuracy by training seed, beside the trivial baselines and the classical pipeline", "",
          __doc__.split("\n\n")[1].replace("\n", " "), ""]
    for sname, ev in sets.items():
        truth = ev.truth
        per: dict[str, dict] = {}
        groups: dict[str, list[str]] = {}
        for row, mid, zm in models:
            per[row] = {"traj": mt.run_model(zm, ev).trajectory}
            if "(zoo before)" not in row:
                groups.setdefault(row.rsplit(" seed ", 1)[0], []).append(row)
        per["mean ProMP"] = {"traj": mt.run_mean(ev).trajectory}
        per["per-region mean"] = {"traj": mt.run_cell_mean(ev).trajectory}
        per["stay at HOME"] = {"traj": mt.run_stay(ev).trajectory}
        if not args.no_classical:
            for name, exact in (("classical (nominal camera)", False), ("classical (exact camera)", True)):
                out = mt.run_classical(ev, exact=exact)
                per[name] = {"traj": out.trajectory, "failures": dict(out.failures)}
        for v in per.values():
            ok = np.isfinite(v["traj"]).all(axis=(1, 2))
            v["ed"] = np.full(len(ev), np.nan)
            v["mse"] = np.full(len(ev), np.nan)
            v["ed"][ok] = end_distances_mm(v["traj"][ok], truth[ok])
            v["mse"][ok] = squared_errors(v["traj"][ok], truth[ok])
        rows, stats = [], {}
        for name, v in per.items():
            st = {k: bootstrap_ci(v[k]) for k in ("ed", "mse")}
            e = v["ed"][np.isfinite(v["ed"])]
            st["ed_p50"] = float(np.median(e)) if len(e) else None
            st["ed_p95"] = float(np.percentile(e, 95)) if len(e) else None
            st["n_ok"] = int(len(e))
            st["failures"] = v.get("failures", {})
            stats[name] = st
            p50 = "n/a" if st["ed_p50"] is None else f"{st['ed_p50']:.1f}"
            p95 = "n/a" if st["ed_p95"] is None else f"{st['ed_p95']:.1f}"
            rows.append(f"| {name} | {ci_text(st['ed'])} | {p50} | {p95} | {ci_text(st['mse'], 4)} | {st['n_ok']}/{len(ev)} |")
        seeds = {}
        for g, names in groups.items():
            eds = np.array([stats[n]["ed"]["mean"] for n in names])
            p50s = np.array([stats[n]["ed_p50"] for n in names])
            sd = lambda a: float(a.std(ddof=1)) if len(a) > 1 else None  # noqa: E731
            seeds[g] = {"n_seeds": len(names), "ave_ed_mean": float(eds.mean()), "ave_ed_sd": sd(eds),
                        "ed_p50_mean": float(p50s.mean()), "ed_p50_sd": sd(p50s)}
        claims = []
        refs = ["mean ProMP", "per-region mean"] + [n for n in per if n.startswith("classical")]
        olds = {mid: row for row, mid, _ in models if "(zoo before)" in row}
        for g, names in groups.items():
            for n in names:
                for b in refs + ([olds[g.split(" ")[0]]] if g.split(" ")[0] in olds else []):
                    claims.append({"a": n, "b": b, "metric": "ed", **paired_test(per[n]["ed"], per[b]["ed"])})
        for g, names in groups.items():  # architectures of one model, seed by seed (the same samples)
            mid, arch = g.split(" ", 1)
            for g2, names2 in groups.items():
                if g2 != g and g2.startswith(mid + " ") and arch != "paper" and g2.endswith(" paper"):
                    for a, b in zip(sorted(names), sorted(names2)):
                        claims.append({"a": a, "b": b, "metric": "ed", **paired_test(per[a]["ed"], per[b]["ed"])})
        for g, names in groups.items():  # residual vs plain head, one architecture, seed by seed and seed-averaged
            mid, arch = g.split(" ", 1)
            plain = groups.get(f"{mid.replace('cnn_residual-', 'cnn-')} {arch}", []) if mid.startswith("cnn_residual-") else []
            for a, b in zip(sorted(names), sorted(plain)):
                claims.append({"a": a, "b": b, "metric": "ed", **paired_test(per[a]["ed"], per[b]["ed"])})
            if len(names) > 1 and len(plain) == len(names):
                mean_a = np.nanmean([per[n]["ed"] for n in names], axis=0)
                mean_b = np.nanmean([per[n]["ed"] for n in plain], axis=0)
                claims.append({"a": f"{g} ({len(names)} seeds, per-sample mean)", "b": f"{g.replace('cnn_residual-', 'cnn-')} "
                               f"({len(plain)} seeds, per-sample mean)", "metric": "ed", **paired_test(mean_a, mean_b)})
        results["sets"][sname] = {"n": int(len(ev)), "ids": list(ev.ids), "methods": stats, "seeds": seeds, "claims": claims}
        md += [f"## {sname} ({len(ev)} samples)", "",
               "| method | AveED mm [95% CI] | ED p50 mm | ED p95 mm | AveMSE rad² [95% CI] | predicted |",
               "|---|---|---|---|---|---|", *rows, ""]
        fails = {n: s["failures"] for n, s in stats.items() if s["failures"]}
        if fails:
            md += ["Classical failures: " + "; ".join(f"{n}: {f}" for n, f in fails.items()), ""]
        md += ["Over training seeds (mean ± sd of the seeds' figures):", ""]
        fmt = lambda m, s: f"{m:.1f} ± {'n/a' if s is None else f'{s:.1f}'}"  # noqa: E731
        md += [f"- {g}: AveED {fmt(s['ave_ed_mean'], s['ave_ed_sd'])} mm, ED p50 {fmt(s['ed_p50_mean'], s['ed_p50_sd'])} mm "
               f"({s['n_seeds']} seeds)" for g, s in seeds.items()]
        md += ["", "Paired tests on the end error (A - B per sample, bootstrap 95% CI, sign-flip p):", "",
               "| A | B | mean diff mm | 95% CI | p | verdict |", "|---|---|---|---|---|---|"]
        md += [f"| {c['a']} | {c['b']} | {c['mean_diff']:+.1f} | [{c['lo']:+.1f}, {c['hi']:+.1f}] | {c['p']:.4f} | {c['verdict']} |"
               for c in claims]
        md.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{NAME}.json").write_text(json.dumps(results, indent=1))
    (args.out / f"{NAME}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
