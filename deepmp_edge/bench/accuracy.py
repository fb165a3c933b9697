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
from deepmp_edge.core.metrics import end_distances_mm, group_metrics, squared_errors
from deepmp_edge.core.preprocess import image_tensor, point_cloud, resize_image, target_encoding_of, target_tensor
from deepmp_edge.core.promp import ProMPConfig, fit_weights, trajectory_to_weights, weights_to_trajectory
from deepmp_edge.core.robot import HOME
from deepmp_edge.core.splits import Split, make_split
from deepmp_edge.io.zoo import TASK_DATASET, TASK_MODELS, ZooError, load_model
from deepmp_edge.bench import baselines as bl
from deepmp_edge.bench import stats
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
    floor_samples: int = 24
    ood_frames: int = 6
    shift_samples: dict = field(default_factory=lambda: {"rtp": 48, "wpp": 56})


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
    train_groups: np.ndarray | None = None
    train_paths: np.ndarray | None = None
    train_targets: np.ndarray | None = None
    paths: np.ndarray | None = None
    meta: list = field(default_factory=list)
    true_extrinsics: list = field(default_factory=list)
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

    def feeds(self, names: list[str], s: slice, target_encoding: str = "pixel") -> dict[str, np.ndarray]:
        """Network inputs ``names`` of samples ``s`` (the target in the card's encoding)."""
        out: dict[str, np.ndarray] = {}
        for n in names:
            if n == "image":
                out[n] = image_tensor(self.images256[s])
            elif n == "target":
                if self.targets is None:
                    raise ZooError("target: this evaluation set has no target pixels")
                nip = None
                if target_encoding == "nipple-polar":
                    ms = self.meta[s]
                    if any(m is None or "nipple_pixel_256" not in m for m in ms):
                        raise ZooError("target: the nipple-polar encoding needs the samples' nipple pixels (meta)")
                    nip = np.array([m["nipple_pixel_256"] for m in ms], float)
                out[n] = target_tensor(self.targets[s], target_encoding, nip)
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
        train_w = (fit_weights([ds.trajectories[i] for i in split.train], config) if len(split.train)
                   else np.zeros((0, config.n_weights)))
    images256 = np.stack([resize_image(ds.images[i]) for i in idx])
    train256 = (np.stack([resize_image(ds.images[i]) for i in split.train]) if len(split.train)
                else np.zeros((0, 256, 256, 3), np.uint8))
    meta = [ds.meta[i] for i in idx]
    true_ext = [np.asarray(m["camera"]["true_extrinsics"]) if m and "camera" in m else None for m in meta]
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
        train_groups=np.asarray(ds.groups)[split.train].astype(str),
        train_paths=None if ds.paths is None else np.asarray(ds.paths)[split.train],
        train_targets=None if ds.targets is None else np.asarray(ds.targets)[split.train],
        paths=None if ds.paths is None else np.asarray(ds.paths)[idx], meta=meta, true_extrinsics=true_ext,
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
    enc = target_encoding_of(card)
    trajs, weights, ood = [], [], []
    for s in range(0, len(ev), chunk):
        sl = slice(s, s + chunk)
        out = zm.run(**ev.feeds(zm.input_names, sl, enc))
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


def run_stay(ev: EvalSet) -> MethodOutput:
    """Trivial baseline: stay at the start state (HOME for RTP, the nipple posture for WPP)."""
    traj = np.repeat(ev.starts[:, None, :].astype(float), ev.config.n_samples, axis=1)
    return MethodOutput(traj, None, np.ones(len(ev), bool), ev.config, note="the start state held for the whole motion")


def run_cell_mean(ev: EvalSet) -> MethodOutput:
    """Trivial baseline: the mean training weights of the sample's cell (WPP: configuration and
    path; RTP: region), the overall mean where a cell has no training sample."""
    if ev.train_groups is None:
        raise ZooError("cell mean: the evaluation set has no training groups")
    test_key = [(g, None if ev.paths is None else int(p)) for g, p in zip(ev.groups, ev.paths if ev.paths is not None else [None] * len(ev))]
    train_key = [(g, None if ev.train_paths is None else int(p)) for g, p in
                 zip(ev.train_groups, ev.train_paths if ev.train_paths is not None else [None] * len(ev.train_groups))]
    overall = ev.train_weights.mean(axis=0)
    w = np.empty((len(ev), ev.train_weights.shape[1]))
    for i, k in enumerate(test_key):
        m = np.array([t == k for t in train_key])
        w[i] = ev.train_weights[m].mean(axis=0) if m.any() else overall
    cell = "configuration x path" if ev.paths is not None else "region"
    return MethodOutput(weights_to_trajectory(w, ev.config), w, np.ones(len(ev), bool), ev.config,
                        note=f"mean training weights of the sample's {cell}")


def run_target_lookup(ev: EvalSet) -> MethodOutput:
    """Trivial baseline (WPP): the weights of the training sample whose target pixel is nearest."""
    if ev.targets is None or ev.train_targets is None:
        raise ZooError("target lookup: needs target pixels")
    w, _ = bl.nearest_neighbour(ev.train_targets.astype(float), ev.targets.astype(float), ev.train_weights)
    return MethodOutput(weights_to_trajectory(w, ev.config), w, np.ones(len(ev), bool), ev.config,
                        note="weights of the training sample with the nearest target pixel (the image unused)")


def run_classical_exact(ev: EvalSet) -> MethodOutput:
    """The classical pipeline with the exact (true) camera pose of each frame instead of the
    calibrated one (RTP samples whose meta records it)."""
    return run_classical(ev, exact=True)


def run_classical(ev: EvalSet, exact: bool = False) -> MethodOutput:
    nominal = camera_extrinsics()
    t_len = ev.config.n_samples
    traj = np.full((len(ev), t_len, 7), np.nan)
    ok = np.zeros(len(ev), bool)
    fails: Counter = Counter()
    for i in range(len(ev)):
        ext = nominal
        if exact and ev.task == "rtp" and i < len(ev.true_extrinsics) and ev.true_extrinsics[i] is not None:
            ext = ev.true_extrinsics[i]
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
    m = group_metrics(out.trajectory[out.ok], truth[out.ok], ev.groups[out.ok])
    mse = np.full(len(ev), np.nan)
    ed = np.full(len(ev), np.nan)
    mse[out.ok] = squared_errors(out.trajectory[out.ok], truth[out.ok])
    ed[out.ok] = end_distances_mm(out.trajectory[out.ok], truth[out.ok])
    m["overall"]["ci95"] = {"ave_mse": stats.bootstrap_ci(mse), "ave_ed_mm": stats.bootstrap_ci(ed),
                            "ed_p50_mm": float(np.nanmedian(ed))}
    m["per_sample"] = {"mse": [None if not np.isfinite(v) else float(v) for v in mse],
                       "ed_mm": [None if not np.isfinite(v) else float(v) for v in ed]}
    return m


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

    try:  # the planner's surface following (its API is being rewritten: use it where it exists)
        from deepmp_edge.planning.planner import MAX_SURFACE_CORRECTION
        from deepmp_edge.planning.surface import follow_surface
    except ImportError:
        follow_surface = None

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
            if ev.task == "wpp" and follow_surface is not None:  # as the planner did: onto the measured skin first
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
# statistics: noise floor, paired claims, OOD gate, held-out domain


def noise_floor(ds, ev: EvalSet, k: int) -> dict:
    """Demo-to-demo spread: a second demonstration of ``k`` test scenes (the phantom of their
    meta, a new teacher draw) against the recorded one.

    The pair's AveMSE is twice the per-demonstration variance, the error of an ideal model that
    predicts the conditional mean; AveED of the pair bounds the end error any model can be
    scored at against one demonstration.
    """
    from deepmp_edge.sim.demonstrations import DemoError, rtp_demo, wpp_demo
    from deepmp_edge.sim.phantom import Phantom

    have = np.array([i for i in range(len(ev)) if ev.meta[i] and "phantom" in ev.meta[i]], int)
    if len(have) == 0 or k <= 0:
        return {"n": 0, "note": "no ground-truth meta (real recordings): scenes cannot be re-demonstrated"}
    trajs, keep = [], []
    for i in _pick(have, k):
        m = ev.meta[int(i)]
        rng = np.random.default_rng([QUICK_SEED, 77, int(i)])
        try:
            ph = Phantom.from_dict(m["phantom"])
            d = rtp_demo(ph, rng) if ev.task == "rtp" else wpp_demo(ph, int(m["path"]), rng)
        except (DemoError, ValueError, KeyError):
            continue
        trajs.append(d.q)
        keep.append(int(i))
    if not keep:
        return {"n": 0, "note": "no scene could be re-demonstrated"}
    second = weights_to_trajectory(fit_weights(trajs, ev.config), ev.config)
    first = ev.truth[keep]
    mse = squared_errors(second, first)
    ed = end_distances_mm(second, first)
    pair_mse = stats.bootstrap_ci(mse)
    return {"n": len(keep), "pair_mse": pair_mse, "pair_ed_mm": stats.bootstrap_ci(ed),
            "per_demo_mse": pair_mse["mean"] / 2.0,
            "note": "a second teacher draw of the same scene against the recorded demonstration"}


def _per_sample(methods: dict, name: str, metric: str) -> np.ndarray | None:
    m = methods.get(name, {}).get("metrics")
    if not m or "per_sample" not in m:
        return None
    return np.array([np.nan if v is None else v for v in m["per_sample"][metric]], float)


def paired_claims(methods: dict, task: str) -> list[dict]:
    """Paired tests of the claims: residual vs plain CNN, deep-MP vs d-DMP, and every model
    against every trivial and learned baseline (per-sample end distance and MSE; A - B < 0
    means A is better)."""
    pairs = [(f"cnn_residual-{task}", f"cnn-{task}", "residual vs plain CNN"),
             (f"cnn_residual-{task}", f"ddmp-{task}", "deep-MP (residual CNN) vs d-DMP"),
             (f"cnn-{task}", f"ddmp-{task}", "deep-MP (CNN) vs d-DMP")]
    models = [k for k, v in methods.items() if v.get("kind") == "model"]
    for mid in models:
        for b in ("stay", "cell_mean", "target_lookup", "mean", "nearest", "classical"):
            pairs.append((mid, f"baseline:{b}", f"{mid} vs baseline {b}"))
    out = []
    for a, b, claim in pairs:
        for metric in ("ed_mm", "mse"):
            xa, xb = _per_sample(methods, a, metric), _per_sample(methods, b, metric)
            if xa is None or xb is None:
                continue
            out.append({"a": a, "b": b, "claim": claim, "metric": metric, **stats.paired_test(xa, xb)})
    return out


OOD_KINDS = ("table only", "a box", "hand-like blob")


def non_phantom_frames(n: int, seed: int) -> dict[str, list[np.ndarray]]:
    """``n`` RGB frames (480x640) of each of :data:`OOD_KINDS` from the home camera: the bare
    table, a box where the phantom would be, and a hand-like blob (a flat skin-coloured palm
    with four fingers, no nipple or areola)."""
    from deepmp_edge.sim.phantom import Phantom
    from deepmp_edge.sim.render import Box, render_scene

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


def _frame_feeds(zm, task: str, rgb: list[np.ndarray], start: np.ndarray, encoding: str) -> dict[str, np.ndarray]:
    from deepmp_edge.core.preprocess import IMAGE_SIZE, draw_target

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
             opts: "AccuracyOptions") -> dict:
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
            scores = np.asarray(zm.run(**_frame_feeds(zm, task, rgb, ev.starts[0], enc))["ood_score"], float).ravel()
            allpos.append(scores)
            entry["auroc"][kind] = stats.auroc(scores, neg)
            entry["refused"][kind] = None if thr is None else float(np.mean(scores > thr))
        entry["auroc"]["all"] = stats.auroc(np.concatenate(allpos), neg)
        res[mid] = entry
    return res


def shift_domain(zoo_dir: Path, data_root: Path, manifest: dict, mids: list[str], task: str, cfg: ProMPConfig,
                 in_domain: dict, opts: "AccuracyOptions", log: Log) -> dict:
    """Every model on a fresh held-out-domain set (``dataset generate --domain shift``): its end
    error (all samples, and those its OOD gate lets through), the gate's refusal rate, and the
    ratio to its in-domain error (the target: within 2x, or refused)."""
    from deepmp_edge.sim import generate, load_dataset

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
        m = _metrics(out, ev)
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
        res["ood_scores"] = [float(v) for v in out.ood]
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
            plan.setdefault((str(tr.get("split", "random")), int(tr.get("split_seed", tr.get("seed", 0)))), []).append(mid)
        split_seed = _card_seed(cards, "split_seed", _card_seed(cards, "seed", 0))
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
            base_fns = [("mean", lambda: run_mean(ev)), ("nearest", lambda: run_nearest(ev, encoder)),
                        ("classical", lambda: run_classical(ev)), ("stay", lambda: run_stay(ev)),
                        ("cell_mean", lambda: run_cell_mean(ev))]
            if task == "wpp":
                base_fns.append(("target_lookup", lambda: run_target_lookup(ev)))
            if task == "rtp" and any(e is not None for e in ev.true_extrinsics):
                base_fns.append(("classical_exact", lambda: run_classical_exact(ev)))
            for name, fn in base_fns:
                t0 = time.perf_counter()
                methods[f"baseline:{name}"] = _method_result("baseline", fn(), ev, safety_config, limit)
                log(f"  baseline {name}: {time.perf_counter() - t0:.1f} s")
            if safety_config is not None:  # what the safety stage makes of the demonstrations themselves
                demo = MethodOutput(ev.truth, trajectory_to_weights(ev.truth, cfg), np.ones(len(ev), bool), cfg,
                                    note="the ProMP reconstruction of each demonstration (ground truth)")
                methods["reference:demo"] = {"kind": "reference", "metrics": None, "n": int(len(ev)), "failed": 0, "failures": {},
                                             "note": demo.note, "safety": run_safety_stage(demo, ev, safety_config, limit)}
            floor = noise_floor(ds, ev, opts.floor_samples if not opts.quick else min(opts.floor_samples, 4))
            log(f"  noise floor: {floor.get('n', 0)} re-demonstrated scenes")
            ood = ood_gate(zoo_dir, manifest, mids, task, ev, methods, opts) if mids else {}
            evaluations.append({
                "task": task,
                "noise_floor": floor,
                "paired_tests": paired_claims(methods, task),
                "ood": ood,
                "shift": shift_domain(zoo_dir, data_root, manifest, mids, task, cfg, methods, opts, log) if not opts.quick else {},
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
        return {"mean": "baseline: mean ProMP", "nearest": "baseline: nearest neighbour", "classical": "baseline: classical",
                "classical_exact": "baseline: classical, exact camera pose", "stay": "baseline: stay at the start",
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
    ood = {k: v for k, v in (ev.get("ood") or {}).items() if isinstance(v, dict)}
    if ood:
        kinds = list(OOD_KINDS)
        out += [f"OOD gate on non-phantom frames ({ev['ood'].get('frames_per_kind')} per kind) against this split's test frames:", ""]
        orows = [[m, *(v["auroc"].get(k) for k in kinds), v["auroc"].get("all"),
                  ", ".join(f"{k}: {v['refused'].get(k):.2f}" for k in kinds if v["refused"].get(k) is not None) or "-",
                  v.get("in_domain_refused")] for m, v in ood.items()]
        out += [markdown_table(["Model", *(f"AUROC {k}" for k in kinds), "AUROC all", "refused share", "in-domain refused"], orows), ""]
    sh = ev.get("shift") or {}
    if sh.get("models"):
        out += [f"Held-out domain (`{sh['dataset']}`, {sh['n']} scenes, parameters outside the training ranges):", ""]
        srows = [[m, _ci(v["ed_mm"]), _ci(v["ed_accepted_mm"]), v["refused"], v["in_domain_ed_mm"], v["ratio"],
                  "yes" if v["within_2x_or_refused"] else "NO"] for m, v in sh["models"].items()]
        out += [markdown_table(["Model", "AveED all mm", "AveED passed by the gate", "refused", "in-domain AveED",
                                "ratio", "within 2x or refused"], srows), ""]
    return out


def stats_fmt(v) -> str:
    return "-" if v is None else f"{v:.4g}"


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
    for ev in res["evaluations"]:
        lines += _statistics_markdown(ev)
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    if machine:
        lines += ["## Machine", "", f"{machine['cpu']}, {machine['usable_cores']} usable cores, Python {machine['python']}, "
                  f"onnxruntime {machine['packages'].get('onnxruntime')}; {res['wall_s']} s wall.", ""]
    return "\n".join(lines)
