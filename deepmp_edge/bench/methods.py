"""The methods ``bench accuracy`` compares, each a function of an :class:`~deepmp_edge.bench.eval_set.EvalSet`
returning a :class:`MethodOutput`: a zoo model's ONNX outputs (:func:`run_model`), the learned
and trivial baselines (mean ProMP, nearest neighbour, per-cell mean, target-pixel lookup, stay at
the start) and the classical pipeline; :func:`method_metrics` scores one against the ground truth.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.bench import baselines as bl
from deepmp_edge.bench import stats
from deepmp_edge.bench.eval_set import EvalSet
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.metrics import end_distances_mm, group_metrics, squared_errors
from deepmp_edge.core.preprocess import target_encoding_of
from deepmp_edge.core.promp import ProMPConfig, trajectory_to_weights, weights_to_trajectory
from deepmp_edge.io.zoo import ZooError
from deepmp_edge.sim.domain import perturb_extrinsics

__all__ = ["CALIBRATION_SD", "MethodOutput", "method_metrics", "run_cell_mean", "run_classical", "run_classical_calibrated",
           "run_classical_exact", "run_mean",
           "run_model", "run_nearest", "run_stay", "run_target_lookup"]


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


#: The calibration error of :func:`run_classical_calibrated`: sd per axis of the rotation (degrees)
#: and translation (m) between the camera pose the pipeline uses and the true one (a typical
#: hand-eye calibration; the training domain's per-frame jitter is 0.2 degrees and 1 mm).
CALIBRATION_SD = (0.5, 0.002)


def run_classical_calibrated(ev: EvalSet, sd: tuple[float, float] = CALIBRATION_SD, seed: int = 0) -> MethodOutput:
    """The classical pipeline with a realistic calibration error: each sample's camera pose is the
    true one (RTP, where the meta records it; else the nominal, the pose WPP home frames are
    rendered from) moved by a seeded random rotation
    and translation of ``sd`` per axis (a new draw per sample: the spread over robots/calibrations)."""
    rng = np.random.default_rng([int(seed), 1729])
    exts = []
    for i in range(len(ev)):
        known = ev.task == "rtp" and i < len(ev.true_extrinsics) and ev.true_extrinsics[i] is not None
        base = ev.true_extrinsics[i] if known else camera_extrinsics()
        exts.append(perturb_extrinsics(base, rng.normal(0.0, np.radians(sd[0]), 3), rng.normal(0.0, sd[1], 3)))
    out = run_classical(ev, extrinsics=exts)
    out.note += f"; camera pose = the true one with a calibration error of sd {sd[0]} deg and {1000 * sd[1]:.0f} mm per axis"
    return out


def run_classical(ev: EvalSet, exact: bool = False, extrinsics: list | None = None) -> MethodOutput:
    """The classical pipeline with the nominal (calibrated) camera pose, the exact one
    (``exact``: RTP samples whose meta records it) or one given per sample (``extrinsics``)."""
    nominal = camera_extrinsics()
    t_len = ev.config.n_samples
    traj = np.full((len(ev), t_len, 7), np.nan)
    ok = np.zeros(len(ev), bool)
    fails: Counter = Counter()
    for i in range(len(ev)):
        ext = nominal
        if exact and ev.task == "rtp" and i < len(ev.true_extrinsics) and ev.true_extrinsics[i] is not None:
            ext = ev.true_extrinsics[i]
        if extrinsics is not None:
            ext = extrinsics[i]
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


def method_metrics(out: MethodOutput, ev: EvalSet) -> dict | None:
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
