"""The out-of-distribution side of ``bench accuracy``: each model's OOD gate on non-phantom frames
(:func:`ood_gate`: AUROC against the test frames, refusal shares) and every model on a fresh
held-out-domain set (:func:`shift_domain`). ``opts`` is the run's
:class:`~deepmp_edge.bench.accuracy.AccuracyOptions`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.refusals import STAGES, chain_summary, frame_verdict
from deepmp_edge.bench.eval_set import QUICK_SEED, EvalSet, Log, build_eval_set
from deepmp_edge.bench.methods import method_metrics, run_classical, run_classical_exact, run_model
from deepmp_edge.core.preprocess import (
    IMAGE_SIZE,
    draw_target,
    image_tensor,
    resize_image,
    target_encoding_of,
    target_tensor,
)
from deepmp_edge.core.camera import camera_extrinsics
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import Split
from deepmp_edge.io.frame_gate import load_frame_gate
from deepmp_edge.io.zoo import TASK_DATASET, ZooError, load_model
from deepmp_edge.planning.planner import Planner
from deepmp_edge.sim import generate, load_dataset
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.domain import DOMAINS
from deepmp_edge.sim.placement import rtp_scene
from deepmp_edge.sim.render import Box, render_scene

__all__ = ["OOD_KINDS", "LOOKS", "frame_feeds", "frame_gate_of", "gate_scores", "non_phantom_frames", "ood_gate", "shift_domain",
           "shift_folders"]


OOD_KINDS = ("table only", "a box", "hand-like blob")
#: How the non-phantom frames are rendered (:func:`non_phantom_frames`).
LOOKS = ("train", "plain")


def non_phantom_frames(n: int, seed: int, look: str = "train") -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``n`` RGB-D frames (480x640) of each of :data:`OOD_KINDS` from the home camera: the bare
    table, a box where the phantom would be, and a hand-like blob (a flat skin-coloured palm
    with four fingers, no nipple or areola).

    ``look``: 'train' draws a training-domain scene first (:func:`deepmp_edge.sim.placement.rtp_scene`:
    the camera's pose jitter and lens, the sensor effects, the gripper, shadows and distractor
    boxes) and replaces only its phantom by the object, so a gate cannot tell the frames apart by
    the nuisances; 'plain' renders the nominal camera without any of them (the first session's
    frames).

    Returns
    -------
    dict kind -> list of (rgb (480, 640, 3) uint8, depth (480, 640) float32 metres)
    """
    if look not in ("train", "plain"):
        raise ValueError(f"look: expected 'train' or 'plain', got {look!r}")
    out: dict[str, list] = {k: [] for k in OOD_KINDS}
    dom = DOMAINS["train"]
    for j in range(n):
        rng = np.random.default_rng([int(seed), 31, j])
        kw: dict = {}
        if look == "train":
            sc = rtp_scene(rng, "ABCD"[j % 4], dom, camera_extrinsics(), None)
            x, y, yaw = sc.phantom.x, sc.phantom.y, sc.phantom.yaw
            kw = {"extrinsics": sc.true_extrinsics, "style": sc.style}
            extra = list(sc.distractors)
        else:
            x, y, yaw = rng.uniform(0.40, 0.52), rng.uniform(-0.15, 0.0), rng.uniform(-np.pi, np.pi)
            extra = []
        out["table only"].append(render_scene(None, rng, clutter=extra or None, **kw))
        colour = tuple(float(c) for c in rng.uniform(0.1, 0.9, 3))
        box = Box(x, y, yaw, (rng.uniform(0.08, 0.14), rng.uniform(0.06, 0.12), rng.uniform(0.03, 0.07)), colour)
        out["a box"].append(render_scene(None, rng, clutter=[box, *extra], **kw))
        skin = (rng.uniform(0.6, 0.9), 0.0, 0.0)
        skin = (skin[0], skin[0] * rng.uniform(0.66, 0.76), skin[0] * rng.uniform(0.5, 0.62))
        palm = Phantom(x, y, yaw, semi_a=0.05, semi_b=0.045, height=0.025, nipple_height=1e-6, areola_contrast=0.0,
                       skin=skin)
        c, sn = np.cos(yaw), np.sin(yaw)
        fingers = [Box(x + c * 0.075 - sn * off, y + sn * 0.075 + c * off, yaw, (0.07, 0.017, 0.018),
                       tuple(np.asarray(skin) * 0.97)) for off in (-0.027, -0.009, 0.009, 0.027)]
        out["hand-like blob"].append(render_scene(palm, rng, clutter=[*fingers, *extra], **kw))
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


def frame_gate_of(zoo_dir: Path):
    """The zoo's frame-level OOD gate (:mod:`deepmp_edge.io.frame_gate`), or None with the reason."""
    try:
        return load_frame_gate(zoo_dir), None
    except ZooError as exc:
        return None, str(exc)


def gate_scores(gate, rgb: list, depth: list) -> tuple[np.ndarray, np.ndarray]:
    """The frame gate's score of each (rgb, depth) pair (NaN where a frame is missing), and of
    each distinct frame: frames shared by several samples (WPP: one per configuration) are
    scored, and counted, once."""
    cache: dict = {}
    out = np.full(len(rgb), np.nan)
    for i, (r, d) in enumerate(zip(rgb, depth)):
        if r is None or d is None:
            continue
        key = (id(r), id(d))
        if key not in cache:
            cache[key] = gate.score(r, d)
        out[i] = cache[key]
    return out, np.array(list(cache.values()), float)


def ood_gate(zoo_dir: Path, manifest: dict, mids: list[str], task: str, ev: EvalSet, methods: dict,
             opts) -> dict:
    """Both OOD gates on non-phantom frames (:func:`non_phantom_frames`, both looks) against this
    evaluation's test frames: AUROC and the refused share of each kind.

    - ``models``: each model's autoencoder score (inside its ONNX graph) against its card's threshold;
    - ``frame_gate``: the zoo's frame-level gate (:mod:`deepmp_edge.core.frame_ood`) against its
      threshold, with its false refusals on the test frames (``in_domain_refused``).
    """
    n = opts.ood_frames if not opts.quick else min(opts.ood_frames, 2)
    if n <= 0:
        return {}
    looks = {look: non_phantom_frames(n, QUICK_SEED, look) for look in LOOKS}
    res: dict = {"frames_per_kind": n, "seed": QUICK_SEED, "looks": list(LOOKS), "models": {}}
    for mid in mids:
        neg = methods.get(mid, {}).get("ood_scores")
        if neg is None:
            continue
        zm = load_model(mid, zoo_dir, threads=opts.threads)
        thr = manifest[mid].get("ood", {}).get("threshold")
        enc = target_encoding_of(manifest[mid])
        entry = {"threshold": thr, "in_domain_refused": None if thr is None else float(np.mean(np.asarray(neg) > thr)),
                 "auroc": {}, "refused": {}}
        for look, frames in looks.items():
            allpos = []
            for kind, fr in frames.items():
                rgb = [f[0] for f in fr]
                scores = np.asarray(zm.run(**frame_feeds(zm, task, rgb, ev.starts[0], enc))["ood_score"], float).ravel()
                allpos.append(scores)
                entry["auroc"][f"{look}: {kind}"] = stats.auroc(scores, neg)
                entry["refused"][f"{look}: {kind}"] = None if thr is None else float(np.mean(scores > thr))
            entry["auroc"][f"{look}: all"] = stats.auroc(np.concatenate(allpos), neg)
        res["models"][mid] = entry
    gate, why = frame_gate_of(zoo_dir)
    if gate is None:
        res["frame_gate"] = {"note": why}
        return res
    _, uniq = gate_scores(gate, ev.rgb, ev.depth)
    fg = {"threshold": gate.threshold, "entry": {k: v for k, v in gate.entry.items() if k not in ("sha256",)},
          "in_domain_frames": int(len(uniq)), "in_domain_refused": stats.proportion_ci(int(np.sum(uniq > gate.threshold)), len(uniq)),
          "in_domain_scores": [float(v) for v in uniq], "auroc": {}, "refused": {}}
    for look, frames in looks.items():
        allpos = []
        for kind, fr in frames.items():
            scores = np.array([gate.score(r, d) for r, d in fr])
            allpos.append(scores)
            fg["auroc"][f"{look}: {kind}"] = stats.auroc(scores, uniq)
            fg["refused"][f"{look}: {kind}"] = float(np.mean(scores > gate.threshold))
        fg["auroc"][f"{look}: all"] = stats.auroc(np.concatenate(allpos), uniq)
    res["frame_gate"] = fg
    return res


def shift_folders(opts, data_root: Path) -> list[Path]:
    """The held-out-domain folders: ``opts.shift_root`` (several joined with ``os.pathsep``: each
    shift dataset carries one systematic camera calibration error, so several sets sample it), or
    ``data_root/shift``."""
    root = getattr(opts, "shift_root", None)
    if not root:
        return [Path(data_root) / "shift"]
    return [Path(p) for p in str(root).split(os.pathsep) if p]


def _chain(planner, ev: EvalSet) -> list:
    """:func:`deepmp_edge.bench.refusals.frame_verdict` of each sample's frame (one per distinct frame), with the
    raw networks' camera-domain check: the rows judge raw predictions."""
    cache: dict = {}
    out = []
    for r, d in zip(ev.rgb, ev.depth):
        if r is None or d is None:
            out.append(None)
            continue
        key = (id(r), id(d))
        if key not in cache:
            cache[key] = frame_verdict(planner, r, d, ev.task, raw=True)
        out.append(cache[key])
    return out


def _calibration_of(meta: dict | None) -> tuple[float, float]:
    p = (meta or {}).get("domain_params") or {}
    return float(p.get("calib_rot_deg", np.nan)), float(p.get("calib_trans", np.nan))


def shift_domain(zoo_dir: Path, data_root: Path, manifest: dict, mids: list[str], task: str, cfg: ProMPConfig,
                 in_domain: dict, opts, log: Log) -> dict:
    """Every model on fresh held-out-domain sets (``dataset generate --domain shift``) behind the
    planner's full refusal chain, as the product runs it (``Planner.perceive``: the camera's
    calibration against the table, the phantom's shape, image/depth consistency, the nipple, the
    frame gate; then, for a raw prediction, the camera's tilt and offset within the training
    domain's, :mod:`deepmp_edge.planning.camera_domain`; then the model's own autoencoder gate,
    ``Planner.predict``).

    Per model: the share refused (Wilson 95 %), by stage; the end error of all samples and of the
    accepted ones (bootstrap 95 %) against twice its in-domain error (the issue-11 target: within
    2x, or refused); how many accepted samples are beyond 2x. Per set: its systematic calibration
    error and the measured camera tilt, so a miss can be traced to a shift parameter.

    WPP: the chain judges the rendered home frames of :func:`~deepmp_edge.bench.eval_set.wpp_home_frames`
    (the sample's phantom through the nominal camera, no sensor effects), so its camera check
    cannot fire there; the RTP rows judge each sample's own frame.
    """
    n = opts.shift_samples.get(task, 0)
    if n <= 0 or not mids:
        return {}
    name = TASK_DATASET[task]
    folders = shift_folders(opts, data_root)
    model_name = mids[0].rsplit("-", 1)[0]
    planner = Planner(model_name, zoo_dir=zoo_dir, threads=opts.threads)
    gate, why = frame_gate_of(zoo_dir)
    rows: dict[str, list] = {m: [] for m in mids}  # per model: (ed, ae_ok)
    verdicts: list = []
    sets = []
    base_rows: dict[str, list] = {}
    base_failed: dict[str, int] = {}
    samples: list[dict] = []
    for k, folder in enumerate(folders):
        path = folder / name
        if not path.is_dir():
            log(f"generating the held-out (shift) {name} set into {path} ({n} samples) ...")
            generate(name, path, seed=QUICK_SEED + 1 + k, samples=n, domain="shift")
        ds = load_dataset(path, cfg, load_depth=False)
        everything = Split("all", 0, np.zeros(0, int), np.zeros(0, int), np.arange(len(ds)))
        ev = build_eval_set(ds, task, everything, cfg)
        vs = _chain(planner, ev)
        verdicts += vs
        samples += [{"set": k, "id": i, "stage": None if v is None else v.stage,
                     "tilt_deg": None if v is None else round(float(np.degrees(v.tilt)), 3),
                     "offset_mm": None if v is None else round(1000 * v.offset, 2),
                     "gate_score": None if v is None else round(v.gate_score, 3),
                     "params": (mt or {}).get("domain_params"), "ed_mm": {}, "ae_ok": {}}
                    for i, v, mt in zip(ev.ids, vs, ev.meta)]
        rot, trans = _calibration_of(ev.meta[0] if ev.meta else None)
        tilts = [v.tilt for v in vs if v is not None]
        acc = [v is not None and v.accepted for v in vs]
        entry = {"dataset": str(path), "n": len(ev), "seed": ds.info.get("seed"), "domain": ds.info.get("domain"),
                 "calib_rot_deg": rot, "calib_trans_mm": 1000 * trans,
                 "tilt_deg_median": float(np.degrees(np.nanmedian(tilts))) if tilts else None,
                 "offset_mm_median": float(1000 * np.nanmedian([v.offset for v in vs if v is not None])) if tilts else None,
                 "chain_accepted": stats.proportion_ci(int(np.sum(acc)), len(acc)), "models": {}}
        for mid in mids:
            zm = load_model(mid, zoo_dir, threads=opts.threads)
            out = run_model(zm, ev, opts.chunk)
            m = method_metrics(out, ev)
            ed = np.array([np.nan if v is None else v for v in m["per_sample"]["ed_mm"]])
            thr = out.ood_threshold
            ae_ok = np.ones(len(ev), bool) if thr is None else out.ood <= thr
            rows[mid] += list(zip(ed, ae_ok))
            for r, e, a in zip(samples[-len(ev):], ed, ae_ok):
                r["ed_mm"][mid] = None if not np.isfinite(e) else round(float(e), 2)
                r["ae_ok"][mid] = bool(a)
            ok = np.array(acc) & ae_ok
            entry["models"][mid] = {"ed_mm": float(np.nanmean(ed)),
                                    "ed_accepted_mm": float(np.nanmean(ed[ok])) if ok.any() else None,
                                    "accepted": int(ok.sum())}
        # the classical pipeline under the set's systematic calibration error, and with the exact pose
        runs = [("classical", run_classical)]
        if task == "rtp" and any(e is not None for e in ev.true_extrinsics):
            runs.append(("classical_exact", run_classical_exact))
        for bname, fn in runs:
            out = fn(ev)
            m = method_metrics(out, ev)
            base_rows.setdefault(bname, []).extend(np.nan if v is None else v for v in (m["per_sample"]["ed_mm"] if m else [None] * len(ev)))
            base_failed[bname] = base_failed.get(bname, 0) + int((~out.ok).sum())
        sets.append(entry)
        log(f"  shift set {path}: {len(ev)} samples, calibration {rot:.2f} deg / {1000 * trans:.1f} mm, "
            f"chain accepted {int(np.sum(acc))}")
    chain_ok = np.array([v is not None and v.accepted for v in verdicts])
    thr = gate.threshold if gate is not None else None
    res: dict = {"datasets": [e["dataset"] for e in sets], "dataset": ", ".join(e["dataset"] for e in sets),
                 "n": len(verdicts), "domain": "shift", "sets": sets, "models": {}, "per_sample": samples,
                 "chain": chain_summary([v for v in verdicts if v is not None], thr)}
    if gate is not None:
        fs = np.array([np.nan if v is None else v.gate_score for v in verdicts])
        res["frame_gate"] = {"threshold": thr, "frames": int(np.isfinite(fs).sum()),
                             "refused": stats.proportion_ci(int(np.sum(fs > thr)), int(np.isfinite(fs).sum())),
                             "samples_refused": float(np.mean(fs > thr))}
    else:
        res["frame_gate"] = {"note": why}
    stage = [None if v is None else v.stage for v in verdicts]
    for mid in mids:
        ed = np.array([r[0] for r in rows[mid]], float)
        ae_ok = np.array([r[1] for r in rows[mid]], bool)
        passed = chain_ok & ae_ok
        ind = in_domain.get(mid, {}).get("metrics") or {}
        ind_ed = ind.get("overall", {}).get("ave_ed_mm")
        acc_ci = stats.bootstrap_ci(ed[passed]) if passed.any() else None
        by_stage = {st: stats.proportion_ci(sum(x == st for x in stage), len(stage)) for st in STAGES if st in stage}
        if np.any(chain_ok & ~ae_ok):
            by_stage["autoencoder"] = stats.proportion_ci(int(np.sum(chain_ok & ~ae_ok)), len(stage))
        res["models"][mid] = {
            "ed_mm": stats.bootstrap_ci(ed), "ed_accepted_mm": acc_ci,
            "refused": float(1.0 - passed.mean()), "refused_ci": stats.proportion_ci(int(np.sum(~passed)), len(passed)),
            "refused_by_stage": by_stage,
            "refused_ae": float(1.0 - ae_ok.mean()),
            "refused_frame_gate": float(np.mean([x == "frame gate" for x in stage])),
            "in_domain_ed_mm": ind_ed,
            "ratio": None if not ind_ed else float(np.nanmean(ed) / ind_ed),
            "ratio_accepted": None if not ind_ed or not passed.any() else float(np.nanmean(ed[passed]) / ind_ed),
            "accepted_beyond_2x": None if not ind_ed else int(np.sum(passed & (ed > 2 * ind_ed))),
            "within_2x_or_refused": bool(ind_ed and (np.nanmean(ed[passed]) <= 2 * ind_ed if passed.any() else True)),
            "within_2x_upper_ci": bool(ind_ed and (acc_ci["hi"] <= 2 * ind_ed if acc_ci and acc_ci.get("hi") is not None
                                                    else not passed.any())),
        }
    res["baselines"] = {}
    for bname, eds in base_rows.items():
        ed = np.array(eds, float)
        ind_ed = ((in_domain.get(f"baseline:{bname}", {}).get("metrics") or {}).get("overall") or {}).get("ave_ed_mm")
        res["baselines"][f"baseline:{bname}"] = {
            "ed_mm": stats.bootstrap_ci(ed), "failed": int(base_failed[bname]), "in_domain_ed_mm": ind_ed,
            "ratio": None if not ind_ed or not np.isfinite(ed).any() else float(np.nanmean(ed) / ind_ed)}
    return res
