"""``bench accuracy``: the paper's Table 1 (RTP-RGBD) and Table 2 (WPP) beside ours, the baselines,
and what the safety stage does to each method's plans.

Protocol
--------
- Data: the generated datasets under ``data_root/<dataset>`` (``data/rtp-rgbd``, ``data/wpp``,
  the zoo build's folders), generated with the zoo cards' dataset seed when absent.
- Test samples: :func:`deepmp_edge.core.splits.make_split` with the split name and seed each zoo
  card records, so every model is scored on samples it never saw; the split sizes are checked
  against the card's. WPP is also split by the paper's experiments WPP9 and WPP4; a zoo model
  appears in those rows only if it was trained on that split (otherwise its test set would
  contain its own training samples).
- Metrics: :func:`deepmp_edge.core.metrics.group_metrics` (AveMSE rad^2, AveED mm) of the ONNX
  model's trajectory against the ProMP reconstruction of the demo, per region A-D or
  configuration I-IV.
- Safety: every method's output goes through :func:`deepmp_edge.safety.make_safe` with the start state
  (HOME for RTP, the demo's first sample for WPP: the robot's state at the nipple), the scene
  from the sample's depth image (:func:`deepmp_edge.safety.scene_from_depth`) and the model card's residual
  covariance. WPP samples carry no depth: their scene comes from a home RGB-D frame rendered
  with the project's renderer (:func:`deepmp_edge.sim.render_scene`) for the phantom recorded
  in the sample's ground-truth ``meta`` (one frame per configuration; the phantom is fixed per
  configuration). AveED after safety is the contact distance of the plan's last 1 kHz sample.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.metrics import end_distances_mm, group_metrics
from deepmp_edge.core.preprocess import image_tensor, point_cloud, resize_image, target_tensor
from deepmp_edge.core.promp import ProMPConfig, fit_weights, trajectory_to_weights, weights_to_trajectory
from deepmp_edge.core.robot import HOME
from deepmp_edge.core.splits import Split, make_split
from deepmp_edge.io.zoo import TASK_DATASET, TASK_MODELS, ZooError, load_model
from deepmp_edge.bench import baselines as bl
from deepmp_edge.bench.tables import markdown_table, zoo_cards
from deepmp_edge.core.paper import PAPER_NAMES, PAPER_SOURCE, PAPER_TABLE1, PAPER_TABLE2, RTP_GROUPS, WPP_GROUPS

__all__ = ["AccuracyOptions", "EvalSet", "run_accuracy", "accuracy_markdown", "select_models"]

Log = Callable[[str], None]


@dataclass(frozen=True)
class AccuracyOptions:
    """What ``bench accuracy`` evaluates.

    Attributes
    ----------
    quick : bool
        CI mode: ``quick_samples`` test samples per split, at most ``quick_models`` zoo models,
        no extra WPP experiment splits.
    wpp_experiments : tuple of str
        The paper's WPP experiments of Table 2.
    with_safety : bool
        Run every plan through the safety stage.
    safety_samples : int or None
        At most this many test samples (evenly spread over the sorted test indices, so over
        every group) go through the safety stage per split and method (about 0.1-0.6 s each on
        2 cores); None: all. Quick mode runs all of its samples.
    threads : int or None
        onnxruntime intra-op threads.
    """

    quick: bool = False
    quick_samples: int = 8
    quick_models: int = 2
    wpp_experiments: tuple[str, ...] = ("WPP9", "WPP4")
    with_safety: bool = True
    safety_samples: int | None = 48
    threads: int | None = None
    chunk: int = 16


@dataclass
class EvalSet:
    """The test samples of one (task, split), with everything every method needs.

    Attributes
    ----------
    task : 'rtp' or 'wpp'
    split : Split (indices into the dataset)
    index : array of int, shape (n,), the evaluated test samples (all of ``split.test`` or a subset)
    ids : list of str; groups : array of str, shape (n,)
    config : ProMPConfig of ``truth``
    trajectories : list of (T_i, 7) raw demos of the test samples
    truth : array, shape (n, T, 7); starts : array, shape (n, 7)
    images256 : array, shape (n, 256, 256, 3), uint8 (WPP: with the target disk)
    targets : array, shape (n, 2) pixels, or None
    rgb, depth : lists of full-resolution home frames (RTP: the sample's own; WPP: rendered per
        configuration), entries None where unavailable
    train_weights : array, shape (n_train, 7 N); train_images256 : (n_train, 256, 256, 3)
    frame_note : str, how the home frames were obtained
    """

    task: str
    split: Split
    index: np.ndarray
    ids: list
    groups: np.ndarray
    config: ProMPConfig
    trajectories: list
    truth: np.ndarray
    starts: np.ndarray
    images256: np.ndarray
    targets: np.ndarray | None
    rgb: list
    depth: list
    train_weights: np.ndarray
    train_images256: np.ndarray
    frame_note: str = ""
    _points: np.ndarray | None = field(default=None, repr=False)
    _scenes: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.ids)

    def truth_for(self, config: ProMPConfig) -> np.ndarray:
        """Ground truth (n, T, 7) in another weight space (a model card with its own ProMP)."""
        if config == self.config:
            return self.truth
        return weights_to_trajectory(fit_weights(self.trajectories, config), config)

    def points(self) -> np.ndarray:
        """PointNet input (n, 1024, 3) from the depth images (same preprocessing as training)."""
        if self._points is None:
            ext = camera_extrinsics()
            self._points = np.stack([point_cloud(d, D435I, ext) for d in self.depth])
        return self._points

    def feeds(self, names: list[str], s: slice) -> dict[str, np.ndarray]:
        """Network inputs ``names`` of samples ``s``."""
        out: dict[str, np.ndarray] = {}
        for n in names:
            if n == "image":
                out[n] = image_tensor(self.images256[s])
            elif n == "target":
                if self.targets is None:
                    raise ZooError("target: this evaluation set has no target pixels")
                out[n] = target_tensor(self.targets[s])
            elif n == "points":
                out[n] = self.points()[s]
            elif n == "start":
                out[n] = self.starts[s].astype(np.float32)
            else:
                raise ZooError(f"{n}: unknown model input")
        return out

    def scene(self, i: int):
        """Collision scene of sample ``i`` (cached; RTP per sample, WPP per home frame)."""
        from deepmp_edge import safety

        key = id(self.depth[i]) if self.depth[i] is not None else None
        if key not in self._scenes:
            if self.depth[i] is None:
                self._scenes[key] = None
            else:
                try:
                    self._scenes[key] = safety.scene_from_depth(self.depth[i], D435I, camera_extrinsics())
                except safety.SceneError as exc:
                    self._scenes[key] = str(exc)
        return self._scenes[key]


# ------------------------------------------------------------------------------------------
# data


def _card_seed(cards: list[dict], key: str, default: int = 0) -> int:
    for c in cards:
        v = c.get("training", {}).get(key)
        if v is not None:
            return int(v)
    return default


#: Without a dataset under ``--data``, ``--quick`` evaluates on a small freshly generated set
#: instead of generating the paper-size ones (so CI need not write 1.4 GB): new scenes from
#: another seed, never seen in training; the baselines are fitted on its own training split,
#: and the tables say so.
QUICK_SAMPLES = {"rtp": 48, "wpp": 56}
QUICK_SEED = 9001


def load_task_dataset(task: str, data_root: Path, seed: int, config: ProMPConfig, log: Log, quick: bool = False):
    """The task's dataset under ``data_root`` (generated with ``seed`` when absent), depth on disk.

    With ``quick`` and no dataset there, a small fresh set of :data:`QUICK_SAMPLES` scenes from
    :data:`QUICK_SEED` instead of the paper-size one.

    Returns
    -------
    (dataset, fresh) : fresh is True for the small quick set
    """
    from deepmp_edge.sim import generate, load_dataset

    name = TASK_DATASET[task]
    path = Path(data_root) / name
    fresh = quick and not path.is_dir()
    if fresh:
        path, seed = Path(data_root) / "quick" / name, QUICK_SEED
    if not path.is_dir():
        log(f"generating the {name} dataset into {path} (seed {seed}) ...")
        generate(name, path, seed=seed, samples=QUICK_SAMPLES[task] if fresh else None)
    return load_dataset(path, config, load_depth=False), fresh


def _pick(test: np.ndarray, n: int | None) -> np.ndarray:
    if n is None or len(test) <= n:
        return np.asarray(test)
    return np.asarray(test)[np.unique(np.linspace(0, len(test) - 1, n).round().astype(int))]


def _wpp_home_frames(ds, index: np.ndarray, seed: int) -> tuple[list, list, str]:
    """One rendered home RGB-D frame per WPP configuration (the phantom recorded in meta)."""
    from deepmp_edge.sim.render import render_scene
    from deepmp_edge.sim.phantom import Phantom

    cache: dict[str, tuple] = {}
    rgb, depth = [], []
    for i in index:
        m = ds.meta[i]
        if not m or "phantom" not in m:
            rgb.append(None)
            depth.append(None)
            continue
        g = str(ds.groups[i])
        if g not in cache:
            rng = np.random.default_rng([int(seed), 7, sum(map(ord, g))])
            cache[g] = render_scene(Phantom.from_dict(m["phantom"]), rng)
        rgb.append(cache[g][0])
        depth.append(cache[g][1])
    note = (
        f"WPP samples have no depth: one home RGB-D frame per configuration rendered with "
        f"deepmp_edge.sim.render_scene for the phantom of the samples' meta ({len(cache)} frames)"
    )
    return rgb, depth, note


def build_eval_set(ds, task: str, split: Split, config: ProMPConfig, n_samples: int | None = None) -> EvalSet:
    """Gather the test samples of ``split`` (or ``n_samples`` of them, evenly spread)."""
    from deepmp_edge.io.inputs import read_depth

    idx = _pick(split.test, n_samples)
    ids = [ds.ids[i] for i in idx]
    trajs = [np.asarray(ds.trajectories[i], dtype=float) for i in idx]
    if ds.config == config:
        truth = ds.resampled[idx]
        train_w = ds.weights[split.train]
    else:
        truth = weights_to_trajectory(fit_weights(trajs, config), config)
        train_w = fit_weights([ds.trajectories[i] for i in split.train], config)
    images256 = np.stack([resize_image(ds.images[i]) for i in idx])
    train256 = np.stack([resize_image(ds.images[i]) for i in split.train])
    if task == "rtp":
        rgb = [ds.images[i] for i in idx]
        depth = [read_depth(ds.root / "depth" / f"{ds.ids[i]}.npy", D435I) for i in idx] if ds.root is not None else [None] * len(idx)
        starts = np.repeat(HOME[None], len(idx), axis=0)
        note = "RTP: each sample's own RGB-D frame"
        targets = None
    else:
        rgb, depth, note = _wpp_home_frames(ds, idx, split.seed)
        starts = np.stack([t[0] for t in trajs])
        targets = ds.targets[idx]
    return EvalSet(
        task=task, split=split, index=idx, ids=ids, groups=np.asarray(ds.groups)[idx].astype(str), config=config,
        trajectories=trajs, truth=truth, starts=starts, images256=images256, targets=targets, rgb=rgb, depth=depth,
        train_weights=train_w, train_images256=train256, frame_note=note,
    )


# ------------------------------------------------------------------------------------------
# methods


@dataclass
class MethodOutput:
    """Predictions of one method on an EvalSet.

    Attributes
    ----------
    trajectory : array (n, T, 7), NaN rows where the method produced nothing
    weights : array (n, 7 N) or None (fed to safety instead of the trajectory when present)
    ok : array of bool (n,)
    failures : Counter of why a sample has no prediction
    ood : array of float (n,) or None, and ood_threshold
    weight_cov : (7 N, 7 N) or None; config : ProMPConfig of the weights
    """

    trajectory: np.ndarray
    weights: np.ndarray | None
    ok: np.ndarray
    config: ProMPConfig
    failures: Counter = field(default_factory=Counter)
    ood: np.ndarray | None = None
    ood_threshold: float | None = None
    weight_cov: np.ndarray | None = None
    note: str = ""


def run_model(zm, ev: EvalSet, chunk: int = 16) -> MethodOutput:
    """A zoo model's ONNX outputs on every sample of ``ev``."""
    card = zm.card
    cfg = ProMPConfig.from_dict(card["promp"]) if "promp" in card else ProMPConfig.for_task(ev.task)
    trajs, weights, ood = [], [], []
    for s in range(0, len(ev), chunk):
        sl = slice(s, s + chunk)
        out = zm.run(**ev.feeds(zm.input_names, sl))
        t = np.asarray(out["trajectory"], dtype=float)
        trajs.append(t)
        weights.append(np.asarray(out["weights"], dtype=float) if "weights" in out else trajectory_to_weights(t, cfg))
        ood.append(np.asarray(out["ood_score"], dtype=float))
    threshold = float(card["ood"]["threshold"]) if "ood" in card else None
    cov = np.asarray(card["residual_cov"], dtype=float) if "residual_cov" in card else None
    return MethodOutput(
        trajectory=np.concatenate(trajs), weights=np.concatenate(weights), ok=np.ones(len(ev), bool), config=cfg,
        ood=np.concatenate(ood), ood_threshold=threshold, weight_cov=cov,
    )


def run_mean(ev: EvalSet) -> MethodOutput:
    w = bl.mean_promp(ev.train_weights, len(ev))
    return MethodOutput(weights_to_trajectory(w, ev.config), w, np.ones(len(ev), bool), ev.config,
                        note=f"mean of {len(ev.train_weights)} training-split weight vectors")


def run_nearest(ev: EvalSet, encoder: bl.Encoder) -> MethodOutput:
    w, _ = bl.nearest_neighbour(encoder.features(ev.train_images256), encoder.features(ev.images256), ev.train_weights)
    return MethodOutput(weights_to_trajectory(w, ev.config), w, np.ones(len(ev), bool), ev.config,
                        note=f"{len(ev.train_weights)} training samples; features: {encoder.kind}")


def run_classical(ev: EvalSet) -> MethodOutput:
    ext = camera_extrinsics()
    t_len = ev.config.n_samples
    traj = np.full((len(ev), t_len, 7), np.nan)
    ok = np.zeros(len(ev), bool)
    fails: Counter = Counter()
    for i in range(len(ev)):
        try:
            if ev.rgb[i] is None or ev.depth[i] is None:
                raise bl.ClassicalFailure("no home RGB-D frame")
            if ev.task == "rtp":
                traj[i], _ = bl.classical_rtp(ev.rgb[i], ev.depth[i], D435I, ext, ev.config, ev.starts[i])
            else:
                traj[i] = bl.classical_wpp(ev.images256[i], ev.rgb[i], ev.depth[i], D435I, ext, ev.config, ev.starts[i])
            ok[i] = True
        except bl.ClassicalFailure as exc:
            fails[str(exc).split(":")[0]] += 1
    note = ("detect_nipple -> back-project -> IK (tactile z down) -> minimum-jerk joint motion from HOME"
            if ev.task == "rtp" else
            "detect_target_disk (256x256) -> back-project with the home depth -> IK (tactile z down) -> "
            "minimum-jerk joint motion from the start state at the nipple")
    return MethodOutput(traj, None, ok, ev.config, failures=fails, note=note)


def _metrics(out: MethodOutput, ev: EvalSet) -> dict | None:
    truth = ev.truth_for(out.config)
    if out.trajectory.shape != truth.shape:
        raise ZooError(f"trajectory: expected shape {truth.shape}, got {out.trajectory.shape}")
    if not out.ok.any():
        return None
    return group_metrics(out.trajectory[out.ok], truth[out.ok], ev.groups[out.ok])


def run_safety_stage(out: MethodOutput, ev: EvalSet, safety_config, limit: int | None = None) -> dict:
    """Every predicted plan through :func:`deepmp_edge.safety.make_safe`; acceptance, reasons, AveED after.

    WPP paths are first put onto the measured skin by :func:`deepmp_edge.planning.surface.follow_surface`
    (refused as 'surface' when the planner would refuse them), exactly as the planner does.

    Returns
    -------
    dict with ``n``, ``accepted``, ``share``, ``reasons`` {stage: count}, ``checks`` {failed
    check: count}, ``ed_raw_mm`` / ``ed_safe_mm`` (mean over accepted samples, per group and
    overall), ``ms_p50``.
    """
    from deepmp_edge import safety

    from deepmp_edge.sim.demonstrations import WPP_END_HEIGHT
    from deepmp_edge.planning.planner import MAX_SURFACE_CORRECTION
    from deepmp_edge.planning.surface import follow_surface

    truth = ev.truth_for(out.config)
    chosen = np.zeros(len(ev), bool)
    chosen[_pick(np.arange(len(ev)), limit)] = True
    reasons: Counter = Counter()
    checks: Counter = Counter()
    errors: Counter = Counter()
    ed_safe = np.full(len(ev), np.nan)
    times = []
    for i in np.flatnonzero(chosen):
        if not out.ok[i]:
            reasons["no plan (method failed)"] += 1
            continue
        scene = ev.scene(i)
        if not isinstance(scene, safety.Scene):
            reasons["no scene" if scene is None else "scene: " + str(scene).split(":")[0]] += 1
            continue
        x = out.weights[i] if out.weights is not None else out.trajectory[i]
        t0 = time.perf_counter()
        try:
            if ev.task == "wpp":  # as the planner does: the path is put onto the measured skin first
                surf = follow_surface(out.trajectory[i], ev.starts[i], scene, min_height=WPP_END_HEIGHT)
                if surf.correction > MAX_SURFACE_CORRECTION:
                    reasons["surface"] += 1
                    continue
                x = surf.q
            plan = safety.make_safe(x, ev.starts[i], scene, ev.task, safety_config, promp_config=out.config,
                                    weight_cov=out.weight_cov)
        except safety.PlanRefused as exc:
            reasons[exc.stage] += 1
            for c in exc.report.failed()[:1]:
                checks[c.name] += 1
            continue
        except Exception as exc:  # a crash inside the safety stage is counted, not hidden
            reasons[f"safety-stage error ({type(exc).__name__})"] += 1
            errors[f"{type(exc).__name__}: {str(exc)[:160]}"] += 1
            continue
        finally:
            times.append(time.perf_counter() - t0)
        ed_safe[i] = end_distances_mm(plan.q[-1][None, None], truth[i, -1][None, None])[0]
    acc = np.isfinite(ed_safe)
    ed_raw = np.full(len(ev), np.nan)
    if out.ok.any():
        ed_raw[out.ok] = end_distances_mm(out.trajectory[out.ok], truth[out.ok])

    def by_group(v: np.ndarray) -> dict:
        res = {g: (float(np.mean(v[acc & (ev.groups == g)])) if np.any(acc & (ev.groups == g)) else None) for g in np.unique(ev.groups)}
        res["overall"] = float(np.mean(v[acc])) if acc.any() else None
        return res

    return {
        "n": int(chosen.sum()),
        "accepted": int(acc.sum()),
        "share": float(acc.sum() / chosen.sum()) if chosen.any() else None,
        "ed_raw_all_mm": float(np.nanmean(ed_raw[chosen])) if np.isfinite(ed_raw[chosen]).any() else None,
        "reasons": dict(reasons.most_common()),
        "checks": dict(checks.most_common()),
        "errors": dict(errors.most_common()),
        "ed_raw_mm": by_group(ed_raw),
        "ed_safe_mm": by_group(ed_safe),
        "ms_p50": float(np.median(times) * 1e3) if times else None,
    }


# ------------------------------------------------------------------------------------------
# driver


def select_models(manifest_models: dict, opts: AccuracyOptions) -> tuple[dict[str, list[str]], list[str]]:
    """Zoo model ids to evaluate per task (paper order) and the ids missing from the zoo."""
    chosen = {t: [f"{m}-{t}" for m in names if f"{m}-{t}" in manifest_models] for t, names in TASK_MODELS.items()}
    missing = [f"{m}-{t}" for t, names in TASK_MODELS.items() for m in names if f"{m}-{t}" not in manifest_models]
    if opts.quick:
        budget, picked = opts.quick_models, {t: [] for t in chosen}
        for k in range(max((len(v) for v in chosen.values()), default=0)):  # round robin over tasks
            for t in chosen:
                if budget and k < len(chosen[t]):
                    picked[t].append(chosen[t][k])
                    budget -= 1
        chosen = picked
    return chosen, missing


def _method_result(kind: str, out: MethodOutput, ev: EvalSet, safety_config, limit: int | None, extra: dict | None = None) -> dict:
    res = {"kind": kind, "metrics": _metrics(out, ev), "n": int(len(ev)), "failed": int((~out.ok).sum()),
           "failures": dict(out.failures), "note": out.note}
    if out.ood is not None:
        res["ood_refused"] = int(np.sum(~(out.ood <= out.ood_threshold))) if out.ood_threshold is not None else None
    if safety_config is not None:
        res["safety"] = run_safety_stage(out, ev, safety_config, limit)
    res.update(extra or {})
    return res


def run_accuracy(zoo_dir: Path, data_root: Path, opts: AccuracyOptions = AccuracyOptions(), log: Log = lambda s: None) -> dict:
    """Evaluate every zoo model and the three baselines; return the JSON-able results."""
    t_start = time.perf_counter()
    notes: list[str] = []
    manifest = zoo_cards(zoo_dir, notes)
    chosen, missing = select_models(manifest, opts)
    safety_config = None
    if opts.with_safety:
        from deepmp_edge import safety

        safety_config = safety.SafetyConfig.load()
    evaluations = []
    for task in ("rtp", "wpp"):
        cards = [manifest[m] for m in chosen[task]]
        cfg = ProMPConfig.from_dict(cards[0]["promp"]) if cards and "promp" in cards[0] else ProMPConfig.for_task(task)
        seed = _card_seed(cards, "dataset_seed", _card_seed(cards, "seed", 0))
        ds, fresh = load_task_dataset(task, data_root, seed, cfg, log, quick=opts.quick)
        if fresh:
            notes.append(f"quick: {task} evaluated on {len(ds.ids)} fresh scenes (seed {QUICK_SEED}, not the training "
                         "dataset); baselines fitted on their training split")
        # (split name, split seed) -> models trained on it
        plan: dict[tuple[str, int], list[str]] = {}
        if fresh:  # one random split of the fresh set for every model
            plan[("random", 0)] = list(chosen[task])
        for mid in chosen[task] if not fresh else ():
            tr = manifest[mid].get("training", {})
            plan.setdefault((str(tr.get("split", "random")), int(tr.get("seed", 0))), []).append(mid)
        split_seed = _card_seed(cards, "seed", 0)
        default = ("random", split_seed) if task == "rtp" else ("WPP9", split_seed)
        if not plan:
            plan[default] = []
        if task == "wpp" and not opts.quick:
            for name in opts.wpp_experiments:
                plan.setdefault((name, split_seed), [])
        encoder_src = None
        for mid in [f"ae-{task}", *chosen[task], *(m for m in manifest if m.endswith(f"-{task}"))]:
            if mid in manifest:
                encoder_src = Path(zoo_dir) / manifest[mid]["file"]
                break
        encoder = bl.Encoder(encoder_src, opts.threads)
        for (split_name, split_seed_k), mids in plan.items():
            try:
                split = make_split(split_name, ds.groups, ds.paths, split_seed_k)
            except ValueError as exc:
                notes.append(f"{task} split {split_name}: skipped ({exc})")
                continue
            ev = build_eval_set(ds, task, split, cfg, opts.quick_samples if opts.quick else None)
            limit = None if opts.quick else opts.safety_samples
            log(f"{task} {split_name} (seed {split_seed_k}): {len(ev)} of {len(split.test)} test samples, models {', '.join(mids) or 'none'}")
            methods: dict[str, dict] = {}
            for mid in mids:
                card = manifest[mid]
                check = {}
                sizes = card.get("training", {}).get("sizes")
                if sizes and sizes != split.sizes() and not fresh:
                    check["split_mismatch"] = f"card records {sizes}, this dataset gives {split.sizes()}"
                    notes.append(f"{mid}: split sizes differ from its card ({check['split_mismatch']})")
                gv = card.get("training", {}).get("generator_version")
                if gv is not None and ds.info.get("generator_version") not in (None, gv):
                    notes.append(f"{mid}: trained on generator {gv}, evaluated on {ds.info.get('generator_version')}")
                t0 = time.perf_counter()
                zm = load_model(mid, zoo_dir, threads=opts.threads)
                out = run_model(zm, ev, opts.chunk)
                methods[mid] = _method_result("model", out, ev, safety_config, limit, {"model": card.get("model"), **check})
                log(f"  {mid}: {time.perf_counter() - t0:.1f} s")
            for name, fn in (("mean", lambda: run_mean(ev)), ("nearest", lambda: run_nearest(ev, encoder)), ("classical", lambda: run_classical(ev))):
                t0 = time.perf_counter()
                methods[f"baseline:{name}"] = _method_result("baseline", fn(), ev, safety_config, limit)
                log(f"  baseline {name}: {time.perf_counter() - t0:.1f} s")
            if safety_config is not None:  # what the safety stage makes of the demonstrations themselves
                demo = MethodOutput(ev.truth, trajectory_to_weights(ev.truth, cfg), np.ones(len(ev), bool), cfg,
                                    note="the ProMP reconstruction of each demonstration (ground truth)")
                methods["reference:demo"] = {"kind": "reference", "metrics": None, "n": int(len(ev)), "failed": 0, "failures": {},
                                             "note": demo.note, "safety": run_safety_stage(demo, ev, safety_config, limit)}
            evaluations.append({
                "task": task,
                "dataset": str(ds.root),
                "dataset_info": {k: ds.info.get(k) for k in ("kind", "generator_version", "seed", "n_samples")},
                "split": split.to_dict(),
                "n_test_evaluated": int(len(ev)),
                "test_ids": ev.ids,
                "frames": ev.frame_note,
                "promp": cfg.to_dict(),
                "methods": methods,
            })
    return {
        "benchmark": "accuracy",
        "quick": opts.quick,
        "options": asdict(opts),
        "zoo": {"dir": str(zoo_dir), "evaluated": [m for t in chosen.values() for m in t], "missing": missing,
                "present": sorted(manifest)},
        "paper_source": PAPER_SOURCE,
        "paper": {"table1": PAPER_TABLE1, "table2": PAPER_TABLE2},
        "evaluations": evaluations,
        "notes": notes,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }


# ------------------------------------------------------------------------------------------
# Markdown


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
        return {"mean": "baseline: mean ProMP", "nearest": "baseline: nearest neighbour", "classical": "baseline: classical"}[method[9:]]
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


def accuracy_markdown(res: dict, machine: dict | None = None) -> str:
    """The results as Markdown: Table 1, Table 2 (WPP9, WPP4), other splits, safety tables."""
    lines = ["# Accuracy benchmark" + (" (quick)" if res["quick"] else ""), ""]
    lines.append(f"AveMSE in rad^2, AveED in mm (tactile contact frame at t = T). Paper numbers: {res['paper_source']}. "
                 "Our numbers: the ONNX models of the zoo on the held-out test split recorded in each model card, "
                 "against the ProMP reconstruction of each demonstration.")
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
                         "Start state: HOME (RTP) or the demonstration's first sample (WPP); WPP paths are first put onto the "
                         "measured skin (deepmp_edge.planning.surface.follow_surface) as the planner does. 'accepted' plans passed all six "
                         "stages; AveED after safety is the contact distance of the plan's final 1 kHz sample, over accepted samples. "
                         "The last row runs the demonstrations themselves through the stage.")
            lines.append("")
            lines.append(_safety_table(ev))
            lines.append("")
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    if machine:
        lines += ["## Machine", "", f"{machine['cpu']}, {machine['usable_cores']} usable cores, Python {machine['python']}, "
                  f"onnxruntime {machine['packages'].get('onnxruntime')}; {res['wall_s']} s wall.", ""]
    return "\n".join(lines)
