"""``bench accuracy``'s results as Markdown (:func:`accuracy_markdown`): Table 1 (RTP-RGBD) and
Table 2 (WPP9, WPP4) beside the paper's, the other splits, the safety-stage tables and the statistics.
"""

from __future__ import annotations

import numpy as np

from deepmp_edge.bench.ood import OOD_KINDS
from deepmp_edge.bench.tables import markdown_table
from deepmp_edge.core.paper import PAPER_NAMES, PAPER_TABLE1, PAPER_TABLE2, RTP_GROUPS, WPP_GROUPS
from deepmp_edge.io.zoo import TASK_MODELS

__all__ = ["accuracy_markdown"]


def _cells(metrics: dict | None, groups: tuple[str, ...]) -> list:
    if metrics is None:
        return [None] * (2 * len(groups) + 3)
    t = metrics["test"]
    mse = [t.get(g, {}).get("ave_mse") for g in groups]
    ed = [t.get(g, {}).get("ave_ed_mm") for g in groups]
    o = metrics["overall"]
    return [*mse, *ed, o["ave_mse"], o["ave_ed_mm"], o["n"]]


def _paper_cells(row: dict, groups: tuple[str, ...]) -> list:
    return [*(row["ave_mse"][g] for g in groups), *(row["ave_ed_mm"][g] for g in groups), None, None, None]


def _label(method: str) -> str:
    if method == "reference:demo":
        return "reference: the demonstration"
    if method.startswith("baseline:"):
        return {"mean": "baseline: mean ProMP", "nearest": "baseline: nearest neighbour", "classical": "baseline: classical",
                "classical_exact": "baseline: classical, exact camera pose",
                "classical_calib": "baseline: classical, calibration error 0.5 deg / 2 mm", "stay": "baseline: stay at the start",
                "cell_mean": "baseline: per-cell mean", "target_lookup": "baseline: target-pixel lookup"}.get(method[9:], method)
    return method


def _accuracy_table(ev: dict, paper: dict, groups: tuple[str, ...], task: str) -> str:
    headers = ["Model", "source", *(f"MSE {g}" for g in groups), *(f"ED {g}" for g in groups), "MSE all", "ED all", "n"]
    rows = []
    methods = ev["methods"]
    names = [n for n in PAPER_NAMES if n in TASK_MODELS[task]]
    for name in names:
        mid = f"{name}-{task}"
        if mid in methods:
            rows.append([mid, "ours", *_cells(methods[mid]["metrics"], groups)])
        elif name in paper:
            rows.append([mid, "ours: not evaluated", *([None] * (2 * len(groups) + 3))])
        if name in paper:
            rows.append([PAPER_NAMES[name], "paper", *_paper_cells(paper[name], groups)])
    for m, res in methods.items():
        if res["kind"] == "baseline":
            rows.append([_label(m), "ours", *_cells(res["metrics"], groups)])
    return markdown_table(headers, rows)


def _safety_table(ev: dict) -> str:
    headers = ["Method", "AveED raw, these samples (mm)", "AveED raw, accepted (mm)", "AveED after safety (mm)", "accepted", "share", "refusals (stage: count)", "failed (no plan)"]
    rows = []
    for m, res in ev["methods"].items():
        s = res.get("safety")
        if s is None:
            continue
        raw_all = s.get("ed_raw_all_mm")
        reasons = "; ".join(f"{k}: {v}" for k, v in s["reasons"].items()) or "none"
        rows.append([_label(m), raw_all, s["ed_raw_mm"]["overall"], s["ed_safe_mm"]["overall"], f"{s['accepted']}/{s['n']}",
                     s["share"], reasons, res["failed"]])
    return markdown_table(headers, rows)


def _ci(c: dict | None, digits: int = 1) -> str:
    if not c or c.get("mean") is None:
        return "-"
    f = f"{{:.{digits}f}}" if digits < 5 else "{:.5f}"
    return f"{f.format(c['mean'])} [{f.format(c['lo'])}, {f.format(c['hi'])}]"


def _statistics_markdown(ev: dict) -> list[str]:
    """Per-evaluation statistics: CIs, noise floor, paired claims, OOD gate, held-out domain."""
    task, split = ev["task"], ev["split"]["name"]
    out = [f"## Statistics: {task.upper()} split {split} (95% bootstrap CIs of the mean over test samples)", ""]
    rows = []
    for m, r in ev["methods"].items():
        met = r.get("metrics")
        if not met or "ci95" not in met["overall"]:
            continue
        ci = met["overall"]["ci95"]
        rows.append([_label(m), _ci(ci["ave_ed_mm"]), ci["ed_p50_mm"], _ci(ci["ave_mse"], 5), met["overall"]["n"]])
    fl = ev.get("noise_floor") or {}
    if fl.get("n"):
        rows.append(["noise floor: a 2nd demonstration of the scene", _ci(fl["pair_ed_mm"]), None,
                     _ci(fl["pair_mse"], 5) + f" (per demo {fl['per_demo_mse']:.5f})", fl["n"]])
    out += [markdown_table(["Method", "AveED mm [95% CI]", "ED p50 mm", "AveMSE rad^2 [95% CI]", "n"], rows), ""]
    if not fl.get("n"):
        out += [f"Noise floor: {fl.get('note', 'not measured')}.", ""]
    tests = ev.get("paired_tests") or []
    if tests:
        out += ["Paired tests (A - B per sample; negative = A better; bootstrap 95% CI, sign-flip p):", ""]
        trs = [[t["claim"], t["metric"], t["mean_diff"], f"[{stats_fmt(t['lo'])}, {stats_fmt(t['hi'])}]", t["p"], t["n"], t["verdict"]]
               for t in tests if t["metric"] == "ed_mm" or not t["b"].startswith("baseline:")]
        out += [markdown_table(["Claim", "metric", "A - B", "95% CI", "p", "n", "verdict"], trs), ""]
    out += _ood_markdown(ev)
    return out


def _pct(p: dict | None) -> str:
    if not p or p.get("share") is None:
        return "-"
    return f"{100 * p['share']:.1f} % [{100 * p['lo']:.1f}, {100 * p['hi']:.1f}] ({p['k']}/{p['n']})"


def _refused_by_look(refused: dict, looks: list) -> str:
    """Mean refused share over the kinds of each look ("train 1.00, plain 0.97")."""
    parts = []
    for lk in looks:
        v = [r for c, r in refused.items() if c.startswith(f"{lk}: ") and r is not None]
        if v:
            parts.append(f"{lk} {np.mean(v):.2f}")
    return ", ".join(parts) or "-"


def _ood_markdown(ev: dict) -> list[str]:
    """Both OOD gates on non-phantom frames, and every model on the held-out domain."""
    out: list[str] = []
    ood = ev.get("ood") or {}
    models = ood.get("models") or {}
    fg = ood.get("frame_gate") or {}
    if models or fg:
        looks = ood.get("looks", ["train"])
        cols = [f"{lk}: {k}" for lk in looks for k in OOD_KINDS]
        out += [f"OOD gates on non-phantom frames ({ood.get('frames_per_kind')} per kind and look, seed {ood.get('seed')}; "
                "look 'train': a training-domain scene with only its phantom replaced, 'plain': the nominal camera, no "
                "sensor effects) against this split's test frames. AUROC: P(a non-phantom frame scores above a test frame); "
                "refused: share above the gate's threshold.", ""]
        rows = []
        if fg.get("auroc"):
            rows.append(["frame gate (zoo frame_ood.npz)", *(fg["auroc"].get(c) for c in cols),
                         *(fg["auroc"].get(f"{lk}: all") for lk in looks),
                         _refused_by_look(fg["refused"], looks), _pct(fg.get("in_domain_refused"))])
        for m, v in models.items():
            rows.append([f"{m} autoencoder score", *(v["auroc"].get(c) for c in cols), *(v["auroc"].get(f"{lk}: all") for lk in looks),
                         _refused_by_look(v["refused"], looks),
                         "-" if v.get("in_domain_refused") is None else f"{100 * v['in_domain_refused']:.1f} %"])
        out += [markdown_table(["Gate", *(f"AUROC {c}" for c in cols), *(f"AUROC {lk}: all" for lk in looks),
                                "refused (mean over kinds)", "in-domain refused (test frames)"], rows), ""]
        if fg.get("note"):
            out += [f"Frame gate: {fg['note']}.", ""]
        elif fg:
            e = fg.get("entry", {})
            out += [f"Frame gate threshold {fg['threshold']:.3f} (validation quantile {e.get('quantile')}, fitted on {e.get('n_fit')} "
                    f"and calibrated on {e.get('n_val')} training-domain frames, none of this split's test frames); "
                    f"{fg.get('in_domain_frames')} distinct test frames scored.", ""]
    sh = ev.get("shift") or {}
    if sh.get("models"):
        g = sh.get("frame_gate") or {}
        gl = (f" The frame gate alone refuses {_pct(g.get('refused'))} of the frames." if g.get("refused") else
              f" Frame gate: {g.get('note', 'not run')}.")
        ch = sh.get("chain") or {}
        sets = sh.get("sets") or []
        out += [f"Held-out domain ({len(sets) or 1} fresh shift set(s), {sh['n']} scenes, parameters outside the training ranges; "
                f"each set carries one systematic camera calibration error).{gl} 'refused' = the planner's full refusal chain "
                "as the product runs it (`Planner.perceive`: camera calibration against the table, phantom shape, image/depth "
                "consistency, nipple, frame gate; for a raw prediction the camera domain: measured tilt and offset within "
                "the training domain's, `planning/camera_domain.py`; then the model's autoencoder gate). The chain refuses "
                f"{_pct(ch.get('refused'))} of the frames: " + ", ".join(f"{k} {_pct(v)}" for k, v in (ch.get('by_stage') or {}).items())
                + ".", ""]
        srows = [[m, _ci(v["ed_mm"]), _ci(v["ed_accepted_mm"]), _pct(v.get("refused_ci")) if v.get("refused_ci") else v["refused"],
                  v["in_domain_ed_mm"], None if v["in_domain_ed_mm"] is None else 2 * v["in_domain_ed_mm"], v.get("ratio_accepted"),
                  v.get("accepted_beyond_2x"), "yes" if v["within_2x_or_refused"] else "NO",
                  "yes" if v.get("within_2x_upper_ci") else "NO"] for m, v in sh["models"].items()]
        out += [markdown_table(["Model", "AveED all mm", "AveED accepted [95% CI]", "refused (chain + AE) [95% CI]",
                                "in-domain AveED", "2x in-domain", "ratio accepted", "accepted beyond 2x",
                                "within 2x or refused (mean)", "(upper CI)"], srows), ""]
        if sets:
            mids = list(sh["models"])
            rows = [[e.get("seed"), e.get("calib_rot_deg"), e.get("calib_trans_mm"), e.get("tilt_deg_median"),
                     e.get("offset_mm_median"), _pct(e.get("chain_accepted")),
                     *(e["models"].get(m, {}).get("ed_accepted_mm") for m in mids)] for e in sets]
            out += ["Per shift set: its systematic calibration error (rotation, translation), the camera tilt and vertical "
                    "offset the planner measures against the table (median), the chain's acceptance, and each model's "
                    "AveED over the samples it accepts (mm):", ""]
            out += [markdown_table(["seed", "calib deg", "calib mm", "tilt deg", "offset mm", "chain accepted",
                                    *(f"{m} accepted AveED" for m in mids)], rows), ""]
        if sh.get("baselines"):
            out += ["The classical pipeline on the same held-out scenes (no gate; the shift domain's camera carries a systematic "
                    "calibration error of 1.5-3 deg and 5-10 mm):", ""]
            brows = [[_label(m), _ci(v["ed_mm"]), v["failed"], v["in_domain_ed_mm"], v["ratio"]] for m, v in sh["baselines"].items()]
            out += [markdown_table(["Method", "AveED mm [95% CI]", "no prediction", "in-domain AveED", "ratio"], brows), ""]
    return out


def _seeds_markdown(sweeps: dict) -> list[str]:
    """Test AveED of every training seed, as each card records it (the committed seed is the best by validation)."""
    rows = []
    for m, sw in sweeps.items():
        ed = np.array([e.get("test_ave_ed_mm", np.nan) for e in sw], float)
        mse = np.array([e.get("test_ave_mse", np.nan) for e in sw], float)
        if not np.isfinite(ed).any():
            continue
        rows.append([m, len(sw), ", ".join(f"{v:.1f}" for v in ed), f"{np.nanmean(ed):.1f} ± {np.nanstd(ed, ddof=1) if len(ed) > 1 else 0:.1f}",
                     f"{np.nanmean(mse):.5f}", ", ".join(str(e.get("seed")) for e in sw)])
    if not rows:
        return []
    return ["## Training seeds (from the model cards)", "",
            "Test-split AveED of each training seed as measured when the zoo was built (same split as above; the committed "
            "model is the seed with the best validation loss):", "",
            markdown_table(["Model", "seeds", "AveED per seed mm", "mean ± sd mm", "AveMSE mean", "seed ids"], rows), ""]


def stats_fmt(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def accuracy_markdown(res: dict, machine: dict | None = None) -> str:
    """The results as Markdown: Table 1, Table 2 (WPP9, WPP4), other splits, safety tables."""
    lines = ["# Accuracy benchmark" + (" (quick)" if res["quick"] else ""), ""]
    lines.append(f"AveMSE in rad^2, AveED in mm (tactile contact frame at t = T). Paper numbers: {res['paper_source']}. "
                 "Our numbers: the ONNX models of the zoo on the held-out test split recorded in each model card, "
                 "against the ProMP reconstruction of each demonstration.")
    lines.append("")
    o = res.get("options") or {}
    if o and not res["quick"]:
        la = res.get("load_avg") or {}
        lines.append(f"Scale of this run: every test sample of each split for the raw rows; {o.get('safety_samples') or 'all'} "
                     f"samples per split and method through the safety stage; {o.get('floor_samples')} re-demonstrated scenes "
                     f"for the noise floor; {o.get('ood_frames')} non-phantom frames per kind and look; held-out domain from "
                     f"`{o.get('shift_root') or 'DATA/shift'}`; WPP experiments {', '.join(o.get('wpp_experiments') or [])}. "
                     f"Wall {res.get('wall_s')} s; 1/5/15-min load average {la.get('start')} at the start, {la.get('end')} at the end "
                     "(a shared 2-core machine).")
        lines.append("")
    z = res["zoo"]
    lines.append(f"Zoo `{z['dir']}`: evaluated {', '.join(z['evaluated']) or 'none'}; "
                 f"missing from the zoo: {', '.join(z['missing']) or 'none'}.")
    lines.append("")
    for ev in res["evaluations"]:
        task, split = ev["task"], ev["split"]
        if task == "rtp" and split["name"] == "random":
            title, paper, groups = "Table 1: RTP-RGBD, per region A-D", PAPER_TABLE1, RTP_GROUPS
        elif task == "wpp" and split["name"] in PAPER_TABLE2:
            title, paper, groups = f"Table 2: {split['name']}, per configuration I-IV", PAPER_TABLE2[split["name"]], WPP_GROUPS
        else:
            groups = RTP_GROUPS if task == "rtp" else WPP_GROUPS
            title, paper = f"{task.upper()} on split {split['name']} (no paper row for this split)", {}
        lines.append(f"## {title}")
        lines.append("")
        lines.append(f"Split `{split['name']}` seed {split['seed']}: train {split['train']}, val {split['val']}, test {split['test']}; "
                     f"evaluated {ev['n_test_evaluated']} test samples of `{ev['dataset']}`.")
        lines.append("")
        lines.append(_accuracy_table(ev, paper, groups, task))
        lines.append("")
        for m, r in ev["methods"].items():
            extra = []
            if r.get("note"):
                extra.append(r["note"])
            if r["failed"]:
                extra.append(f"no prediction for {r['failed']} sample(s): " + ", ".join(f"{k} {v}" for k, v in r["failures"].items()))
            if r.get("ood_refused"):
                extra.append(f"{r['ood_refused']} test image(s) above the OOD threshold (the planner would refuse them)")
            if r.get("split_mismatch"):
                extra.append("split mismatch: " + r["split_mismatch"])
            if extra:
                lines.append(f"- {_label(m)}: " + "; ".join(extra))
        lines.append("")
        if any("safety" in r for r in ev["methods"].values()):
            lines.append(f"### Safety stage on the same samples ({split['name']})")
            lines.append("")
            n_s = next((r["safety"]["n"] for r in ev["methods"].values() if "safety" in r), 0)
            lines.append(f"{n_s} of the {ev['n_test_evaluated']} test samples (evenly spread over the groups). Scenes: {ev['frames']}. "
                         "Start state: HOME (RTP) or the demonstration's first sample (WPP); each output goes to the stage as "
                         "predicted (the planner's conditioning on the measured skin is not applied: bench task measures the "
                         "planner). 'accepted' plans passed all six "
                         "stages; AveED after safety is the contact distance of the plan's final 1 kHz sample, over accepted samples. "
                         "The last row runs the demonstrations themselves through the stage.")
            lines.append("")
            lines.append(_safety_table(ev))
            lines.append("")
    for ev in res["evaluations"]:
        lines += _statistics_markdown(ev)
    lines += _seeds_markdown(res.get("seed_sweeps") or {})
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    if machine:
        lines += ["## Machine", "", f"{machine['cpu']}, {machine['usable_cores']} usable cores, Python {machine['python']}, "
                  f"onnxruntime {machine['packages'].get('onnxruntime')}; {res['wall_s']} s wall.", ""]
    return "\n".join(lines)
