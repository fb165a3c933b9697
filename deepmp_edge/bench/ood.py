"""The out-of-distribution side of ``bench accuracy``: each model's OOD gate on non-phantom frames
(:func:`ood_gate`: AUROC against the test frames, refusal shares) and every model on a fresh
held-out-domain set (:func:`shift_domain`). ``opts`` is the run's
:class:`~deepmp_edge.bench.accuracy.AccuracyOptions`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.eval_set import QUICK_SEED, EvalSet, Log, build_eval_set
from deepmp_edge.bench.methods import method_metrics, run_model
from deepmp_edge.core.preprocess import (
    IMAGE_SIZE,
    draw_target,
    image_tensor,
    resize_image,
    target_encoding_of,
    target_tensor,
)
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import Split
from deepmp_edge.io.zoo import TASK_DATASET, load_model
from deepmp_edge.sim import generate, load_dataset
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import Box, render_scene

__all__ = ["OOD_KINDS", "frame_feeds", "non_phantom_frames", "ood_gate", "shift_domain"]


OOD_KINDS = ("table only", "a box", "hand-like blob")


def non_phantom_frames(n: int, seed: int) -> dict[str, list[np.ndarray]]:
    """``n`` RGB frames (480x640) of each of :data:`OOD_KINDS` from the home camera: the bare
    table, a box where the phantom would be, and a hand-like blob (a flat skin-coloured palm
    with four fingers, no nipple or areola)."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in OOD_KINDS}
    for j in range(n):
        rng = np.random.default_rng([int(seed), 31, j])
        x, y, yaw = rng.uniform(0.40, 0.52), rng.uniform(-0.15, 0.0), rng.uniform(-np.pi, np.pi)
        out["table only"].append(render_scene(None, rng)[0])
        colour = tuple(float(c) for c in rng.uniform(0.1, 0.9, 3))
        box = Box(x, y, yaw, (rng.uniform(0.08, 0.14), rng.uniform(0.06, 0.12), rng.uniform(0.03, 0.07)), colour)
        out["a box"].append(render_scene(None, rng, clutter=[box])[0])
        skin = (rng.uniform(0.6, 0.9), 0.0, 0.0)
        skin = (skin[0], skin[0] * rng.uniform(0.66, 0.76), skin[0] * rng.uniform(0.5, 0.62))
        palm = Phantom(x, y, yaw, semi_a=0.05, semi_b=0.045, height=0.025, nipple_height=1e-6, areola_contrast=0.0,
                       skin=skin)
        c, sn = np.cos(yaw), np.sin(yaw)
        fingers = [Box(x + c * 0.075 - sn * off, y + sn * 0.075 + c * off, yaw, (0.07, 0.017, 0.018),
                       tuple(np.asarray(skin) * 0.97)) for off in (-0.027, -0.009, 0.009, 0.027)]
        out["hand-like blob"].append(render_scene(palm, rng, clutter=fingers)[0])
    return out


def frame_feeds(zm, task: str, rgb: list[np.ndarray], start: np.ndarray, encoding: str) -> dict[str, np.ndarray]:
    centre = np.array([IMAGE_SIZE / 2.0, IMAGE_SIZE / 2.0])
    small = [resize_image(im) for im in rgb]
    if task == "wpp":
        small = [draw_target(im, centre) for im in small]
    feeds: dict[str, np.ndarray] = {}
    for n in zm.input_names:
        if n == "image":
            feeds[n] = image_tensor(np.stack(small))
        elif n == "target":
            nip = np.repeat(centre[None], len(rgb), axis=0)
            feeds[n] = target_tensor(np.repeat(centre[None], len(rgb), axis=0), encoding, nip)
        elif n == "start":
            feeds[n] = np.repeat(np.asarray(start, np.float32)[None], len(rgb), axis=0)
        elif n == "points":
            feeds[n] = np.zeros((len(rgb), 1024, 3), np.float32)  # no depth of these frames: an empty cloud
    return feeds


def ood_gate(zoo_dir: Path, manifest: dict, mids: list[str], task: str, ev: EvalSet, methods: dict,
             opts) -> dict:
    """AUROC of each model's OOD score separating non-phantom frames from this evaluation's test
    frames, and the share of each kind the gate (score > the card's threshold) refuses."""
    n = opts.ood_frames if not opts.quick else min(opts.ood_frames, 2)
    if n <= 0:
        return {}
    frames = non_phantom_frames(n, QUICK_SEED)
    res: dict = {"frames_per_kind": n}
    for mid in mids:
        neg = methods.get(mid, {}).get("ood_scores")
        if neg is None:
            continue
        zm = load_model(mid, zoo_dir, threads=opts.threads)
        thr = manifest[mid].get("ood", {}).get("threshold")
        enc = target_encoding_of(manifest[mid])
        entry = {"threshold": thr, "in_domain_refused": None if thr is None else float(np.mean(np.asarray(neg) > thr)),
                 "auroc": {}, "refused": {}}
        allpos = []
        for kind, rgb in frames.items():
            scores = np.asarray(zm.run(**frame_feeds(zm, task, rgb, ev.starts[0], enc))["ood_score"], float).ravel()
            allpos.append(scores)
            entry["auroc"][kind] = stats.auroc(scores, neg)
            entry["refused"][kind] = None if thr is None else float(np.mean(scores > thr))
        entry["auroc"]["all"] = stats.auroc(np.concatenate(allpos), neg)
        res[mid] = entry
    return res


def shift_domain(zoo_dir: Path, data_root: Path, manifest: dict, mids: list[str], task: str, cfg: ProMPConfig,
                 in_domain: dict, opts, log: Log) -> dict:
    """Every model on a fresh held-out-domain set (``dataset generate --domain shift``): its end
    error (all samples, and those its OOD gate lets through), the gate's refusal rate, and the
    ratio to its in-domain error (the target: within 2x, or refused)."""
    n = opts.shift_samples.get(task, 0)
    if n <= 0 or not mids:
        return {}
    name = TASK_DATASET[task]
    path = Path(data_root) / "shift" / name
    if not path.is_dir():
        log(f"generating the held-out (shift) {name} set into {path} ({n} samples) ...")
        generate(name, path, seed=QUICK_SEED + 1, samples=n, domain="shift")
    ds = load_dataset(path, cfg, load_depth=False)
    everything = Split("all", 0, np.zeros(0, int), np.zeros(0, int), np.arange(len(ds)))
    ev = build_eval_set(ds, task, everything, cfg)
    res: dict = {"dataset": str(path), "n": len(ev), "domain": ds.info.get("domain"), "models": {}}
    for mid in mids:
        zm = load_model(mid, zoo_dir, threads=opts.threads)
        out = run_model(zm, ev, opts.chunk)
        m = method_metrics(out, ev)
        ed = np.array([np.nan if v is None else v for v in m["per_sample"]["ed_mm"]])
        thr = out.ood_threshold
        passed = np.ones(len(ev), bool) if thr is None else out.ood <= thr
        ind = in_domain.get(mid, {}).get("metrics") or {}
        ind_ed = ind.get("overall", {}).get("ave_ed_mm")
        res["models"][mid] = {
            "ed_mm": stats.bootstrap_ci(ed), "ed_accepted_mm": stats.bootstrap_ci(ed[passed]),
            "refused": float(1.0 - passed.mean()), "in_domain_ed_mm": ind_ed,
            "ratio": None if not ind_ed else float(np.nanmean(ed) / ind_ed),
            "within_2x_or_refused": bool(ind_ed and (np.nanmean(ed[passed]) <= 2 * ind_ed if passed.any() else True)),
        }
    return res
