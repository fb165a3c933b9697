"""Build one zoo entry: prepare the data, train (autoencoder first, frozen), export, verify, record.

:func:`build` runs the whole chain for one (model, task) and rewrites that model's card in
``zoo/manifest.json``; :func:`prepare` turns a loaded dataset into network inputs with the one
preprocessing of :mod:`deepmp_edge.core.preprocess`. Checkpoints (for the torch side of
``deepmp-edge verify``) go to ``checkpoints/`` (not committed).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from deepmp_edge.core import dmp as dmp_mod
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.dmp import DMPConfig
from deepmp_edge.core.metrics import group_metrics
from deepmp_edge.core.preprocess import (
    PREPROCESS_VERSION,
    image_tensor,
    point_cloud,
    resize_image,
    target_tensor,
)
from deepmp_edge.core.promp import (
    ProMPConfig,
    fit_weights,
    phase,
    trajectory_to_weights,
    weights_to_trajectory,
)
from deepmp_edge.core.robot import HOME
from deepmp_edge.core.splits import Split, make_split
from deepmp_edge.io.zoo import TASK_DATASET, TASK_MODELS, ZOO_DIR, load_manifest, sha256_file
from deepmp_edge.io.signing import SIGNING_KEY_ENV, sign_manifest

from deepmp_edge.export.model_card import write_model_card
from deepmp_edge.export.zoo_install import embed_card, write_manifest
from deepmp_edge.export.losses import dmp_map, mse, promp_map, trajectory_rmse
from deepmp_edge.export.models import DEPARTURES, Autoencoder, ZooGraph, build_head
from deepmp_edge.export.onnx_export import (
    OPSET,
    PARITY_TOL,
    ExportError,
    export_graph,
    ort_outputs,
    parity,
    parity_ok,
    torch_outputs,
)
from deepmp_edge.export.train import EpochReport, TrainConfig, TrainResult, seed_everything, train

__all__ = [
    "MODELS",
    "TASK_DATASET",
    "TaskData",
    "BuildOptions",
    "prepare",
    "promp_fit_rmse",
    "promp_fit_summary",
    "start_conditioned_metrics",
    "train_autoencoder",
    "train_head",
    "build",
    "checkpoint_graph",
    "torch_parity",
    "CHECKPOINT_DIR",
]

MODELS = TASK_MODELS
CHECKPOINT_DIR = Path(os.environ.get("DEEPMP_EDGE_CHECKPOINTS", Path(__file__).resolve().parent.parent / "checkpoints"))
OOD_PERCENTILE = 99.5
N_GOLDEN = 3


@dataclass
class TaskData:
    """A dataset as network inputs (all float32 torch-ready numpy arrays, first axis = sample).

    Attributes
    ----------
    task : str
    images : (B, 3, 256, 256) float32; images_u8 : (B, 256, 256, 3) uint8 (the same, resized)
    targets : (B, target_width) encoded WPP targets or None; points : (B, 1024, 3) or None; starts : (B, 7)
    target_encoding : str, the :data:`preprocess.TARGET_ENCODINGS` entry of ``targets``
    weights : (B, 7 N) ground-truth ProMP weights; truth : (B, T, 7) their reconstruction
    dmp_params : (B, 7 + 7 K) DMP fits of the demos (scaling statistics of the d-DMP)
    groups : (B,) str; paths : (B,) int or None
    promp : ProMPConfig; dmp : DMPConfig
    meta : dict (dataset kind, generator version and seed, fingerprint)
    trajectories : list of (T_i, 7) demos
    """

    task: str
    images: np.ndarray
    images_u8: np.ndarray
    targets: np.ndarray | None
    points: np.ndarray | None
    starts: np.ndarray
    weights: np.ndarray
    truth: np.ndarray
    dmp_params: np.ndarray
    groups: np.ndarray
    paths: np.ndarray | None
    promp: ProMPConfig
    dmp: DMPConfig
    meta: dict
    trajectories: list = field(default_factory=list)
    target_encoding: str = "pixel"

    def __len__(self) -> int:
        return len(self.images)


def _fingerprint(ids: np.ndarray, trajectories: list, images: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update("\n".join(map(str, ids)).encode())
    for t in trajectories:
        h.update(np.ascontiguousarray(t, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(images[:, ::16, ::16]).tobytes())
    return h.hexdigest()[:16]


def prepare(dataset: object, task: str, promp: ProMPConfig | None = None, dmp: DMPConfig | None = None,
            target_encoding: str = "pixel") -> TaskData:
    """Network inputs and targets of a loaded dataset (``deepmp_edge.sim.load_dataset``).

    Images go through :func:`preprocess.image_tensor` (WPP images already carry the disk),
    targets through :func:`preprocess.target_tensor`, depth through :func:`preprocess.point_cloud`
    with the D435i and the home camera pose. The start state is HOME for RTP and the demo's
    first sample for WPP. ``target_encoding`` ('pixel', 'fourier', 'nipple-polar') is recorded in
    the card; 'nipple-polar' needs each sample's ``nipple_pixel_256`` (generated meta).
    """
    if task not in MODELS:
        raise ValueError(f"task: expected 'rtp' or 'wpp', got {task!r}")
    promp = promp or ProMPConfig.for_task(task)
    dmp = dmp or DMPConfig()
    ds = dataset
    trajectories = [np.asarray(t, dtype=np.float64) for t in ds.trajectories]
    weights = fit_weights(trajectories, promp)  # the same ridge fit the dataset uses, with this config
    images_u8 = np.stack([resize_image(im) for im in ds.images])
    images = image_tensor(images_u8)
    targets = None
    if task == "wpp":
        if ds.targets is None:
            raise ValueError("dataset: a WPP dataset needs target pixels")
        nipples = None
        if target_encoding == "nipple-polar":
            if any(m is None or "nipple_pixel_256" not in m for m in ds.meta):
                raise ValueError("dataset: the nipple-polar encoding needs every sample's meta nipple_pixel_256")
            nipples = np.array([m["nipple_pixel_256"] for m in ds.meta], dtype=float)
        targets = target_tensor(ds.targets, target_encoding, nipples)
    points = None
    if task == "rtp" and getattr(ds, "depth", None) is not None:
        ext = camera_extrinsics()
        points = np.stack([point_cloud(d, D435I, ext) for d in ds.depth])
    starts = np.repeat(HOME[None], len(trajectories), axis=0) if task == "rtp" else np.stack([t[0] for t in trajectories])
    fits = [dmp_mod.fit(t, dmp) for t in trajectories]
    dmp_params = np.concatenate([dmp_mod.pack(g[None], w[None]) for _, g, w in fits])
    info = dict(getattr(ds, "info", None) or {})
    meta = {
        "dataset": getattr(ds, "kind", None) or TASK_DATASET[task],
        "generator_version": info.get("generator_version"),
        "dataset_seed": info.get("seed"),
        "fingerprint": _fingerprint(np.asarray(ds.ids), trajectories, images_u8),
    }
    return TaskData(
        task=task,
        images=images,
        images_u8=images_u8,
        targets=targets,
        points=points,
        starts=starts.astype(np.float32),
        weights=weights,
        truth=weights_to_trajectory(weights, promp),
        dmp_params=dmp_params,
        groups=np.asarray(ds.groups).astype(str),
        paths=None if getattr(ds, "paths", None) is None else np.asarray(ds.paths),
        promp=promp,
        dmp=dmp,
        meta=meta,
        trajectories=trajectories,
        target_encoding=target_encoding,
    )


def promp_fit_rmse(trajectories: list, config: ProMPConfig) -> dict:
    """Reconstruction error of the ridge ProMP fit on the demos' own phase grids.

    Returns
    -------
    dict with ``rmse`` (rad, over every sample of every demo), ``max_abs`` (rad) and
    ``weight_range`` [min, max] of the fitted weights.
    """
    w = fit_weights(trajectories, config)
    sq, worst = [], 0.0
    for wi, t in zip(w, trajectories):
        rec = weights_to_trajectory(wi, config, z=phase(len(t)))
        sq.append(((rec - t) ** 2).ravel())
        worst = max(worst, float(np.abs(rec - t).max()))
    return {"rmse": float(np.sqrt(np.concatenate(sq).mean())), "max_abs": worst, "weight_range": [float(w.min()), float(w.max())]}


def promp_fit_summary(data: TaskData) -> dict:
    """ProMP reconstruction error of the demos with the zoo's config and with the reference's h."""
    ref = ProMPConfig.reference(data.task).with_(ridge=data.promp.ridge)
    return {
        "n_basis": data.promp.n_basis,
        "zoo_width": data.promp.width,
        "zoo": promp_fit_rmse(data.trajectories, data.promp),
        "reference_width": ref.width,
        "reference": promp_fit_rmse(data.trajectories, ref),
    }


def _t(a: np.ndarray | None) -> torch.Tensor | None:
    return None if a is None else torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


# ----------------------------------------------------------------------------------------------
# autoencoder


def _ae_loss(ae: Autoencoder, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return mse(ae(batch["image"])[1], batch["image"])


def _ae_scores(ae: Autoencoder, images: np.ndarray, chunk: int = 64) -> np.ndarray:
    ae.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(images), chunk):
            x = _t(images[s : s + chunk])
            out.append(Autoencoder.score(x, ae(x)[1]).numpy())
    return np.concatenate(out)


def train_autoencoder(
    data: TaskData,
    split: Split,
    cfg: TrainConfig,
    checkpoint_dir: Path = CHECKPOINT_DIR,
    on_epoch: Callable[[EpochReport], None] | None = None,
    reuse: bool = True,
) -> tuple[Autoencoder, dict]:
    """Train (or reuse the checkpoint of) the task's autoencoder on the training split.

    Returns
    -------
    ae : Autoencoder (eval mode, to be frozen)
    info : dict for the card (epochs, wall time, validation/test MSE, OOD threshold)
    """
    key = {"fingerprint": data.meta["fingerprint"], "split": split.to_dict(), "train": cfg.to_dict()}
    path = Path(checkpoint_dir) / f"ae-{data.task}.pt"
    ae = Autoencoder()
    if reuse and path.is_file():
        ck = torch.load(path, weights_only=True)
        if ck.get("key") == json.dumps(key, sort_keys=True):
            ae.load_state_dict(ck["state_dict"])
            ae.eval()
            return ae, json.loads(ck["info"])
    seed_everything(cfg.seed, cfg.threads)
    ae = Autoencoder()
    res = train(ae, _ae_loss, {"image": _t(data.images[split.train])}, {"image": _t(data.images[split.val])}, cfg, on_epoch)
    train_scores = _ae_scores(ae, data.images[split.train])
    test_scores = _ae_scores(ae, data.images[split.test])
    info = {
        "epochs_run": res.epochs_run,
        "best_epoch": res.best_epoch,
        "val_mse": res.best_val,
        "test_mse": float(test_scores.mean()),
        "wall_s": round(res.wall_s, 1),
        "stopped": res.stopped,
        "lr": cfg.lr,
        "batch": cfg.batch,
        "ood": {
            "threshold": float(np.percentile(train_scores, OOD_PERCENTILE)),
            "percentile": OOD_PERCENTILE,
            "train_mean": float(train_scores.mean()),
        },
        "parameters": int(sum(p.numel() for p in ae.parameters())),
        "curve": _curve(res),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"key": json.dumps(key, sort_keys=True), "state_dict": ae.state_dict(), "info": json.dumps(info)}, path)
    return ae, info


def _curve(res: TrainResult) -> dict:
    """The training curve for the card: per-epoch training and validation loss (4 significant digits)."""
    return {"train": [float(f"{a:.4g}") for a, _ in res.history], "val": [float(f"{b:.4g}") for _, b in res.history]}


# ----------------------------------------------------------------------------------------------
# heads


def _target_dim(data: TaskData) -> int:
    return 2 if data.targets is None else int(data.targets.shape[1])


def _graph(model: str, data: TaskData, ae: Autoencoder, split: Split) -> ZooGraph:
    tr = split.train
    if model == "ddmp":
        mean = data.dmp_params[tr].mean(axis=0)
        std = data.dmp_params[tr].std(axis=0) + 1e-3
        head = build_head(model, data.task, data.dmp.n_params, mean, std, target_dim=_target_dim(data))
        tmap = dmp_map(data.dmp)
    else:
        head = build_head(model, data.task, data.promp.n_weights, data.weights[tr].mean(axis=0),
                          target_dim=_target_dim(data))
        tmap = promp_map(data.promp)
    for p in ae.parameters():
        p.requires_grad_(False)
    return ZooGraph(ae, head, tmap)


def _features(ae: Autoencoder, images: np.ndarray, chunk: int = 64) -> np.ndarray:
    ae.eval()
    with torch.no_grad():
        return np.concatenate([ae.encode(_t(images[s : s + chunk])).numpy() for s in range(0, len(images), chunk)])


def _head_loss(graph: ZooGraph, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    _, traj = graph.predict(batch.get("z"), batch.get("target"), batch.get("points"), batch.get("start"))
    return trajectory_rmse(traj, batch["truth"])


def _batch_dict(graph: ZooGraph, data: TaskData, z: np.ndarray, idx: np.ndarray) -> dict[str, torch.Tensor]:
    d = {"truth": _t(data.truth[idx])}
    if graph.head.uses_points:
        d["points"] = _t(data.points[idx])
    else:
        d["z"] = _t(z[idx])
    if graph.head.uses_target:
        d["target"] = _t(data.targets[idx])
    if graph.head.uses_start:
        d["start"] = _t(data.starts[idx])
    return d


def graph_inputs(graph: ZooGraph, data: TaskData, idx: np.ndarray) -> dict[str, np.ndarray]:
    """The ONNX inputs of samples ``idx``, by input name."""
    src = {"image": data.images, "target": data.targets, "points": data.points, "start": data.starts}
    return {n: np.ascontiguousarray(src[n][idx], dtype=np.float32) for n in graph.input_names}


def train_head(
    model: str,
    data: TaskData,
    ae: Autoencoder,
    split: Split,
    cfg: TrainConfig,
    on_epoch: Callable[[EpochReport], None] | None = None,
) -> tuple[ZooGraph, TrainResult]:
    """Train head ``model`` on the frozen bottleneck (or point cloud) through the trajectory loss."""
    seed_everything(cfg.seed, cfg.threads)
    graph = _graph(model, data, ae, split)
    z = None if graph.head.uses_points else _features(ae, data.images)
    res = train(
        graph,
        _head_loss,
        _batch_dict(graph, data, z, split.train),
        _batch_dict(graph, data, z, split.val),
        cfg,
        on_epoch,
        parameters=graph.head.parameters(),
    )
    return graph, res


# ----------------------------------------------------------------------------------------------
# the card


def _io_spec(name: str, arr: np.ndarray) -> dict:
    return {"name": name, "shape": ["batch", *map(int, arr.shape[1:])], "dtype": "float32"}


def _run_ort_chunks(path: Path, inputs: dict[str, np.ndarray], chunk: int = 64) -> dict[str, np.ndarray]:
    n = len(inputs["image"])
    parts = [ort_outputs(path, {k: v[s : s + chunk] for k, v in inputs.items()}) for s in range(0, n, chunk)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _parity_chunks(graph: ZooGraph, path: Path, inputs: dict[str, np.ndarray], chunk: int = 64) -> tuple[float, dict, dict]:
    n = len(inputs["image"])
    worst, per, scale = 0.0, {}, {}
    for s in range(0, n, chunk):
        w, p, sc = parity(graph, path, {k: v[s : s + chunk] for k, v in inputs.items()})
        worst = max(worst, w)
        for k, v in p.items():
            per[k] = max(per.get(k, 0.0), v)
            scale[k] = max(scale.get(k, 0.0), sc[k])
    return worst, per, scale


def start_conditioned_metrics(onnx_path: Path, data: TaskData, split: Split) -> dict:
    """Test metrics of a ProMP model after conditioning its prediction on the start state.

    The robot knows its joint state when it plans, so the planner can condition the predicted
    weights on q(z=0) = start (:func:`deepmp_edge.core.promp.condition`) with the residual covariance
    as prior. Here that covariance comes from the validation split (not the test split it is
    evaluated on).

    Returns
    -------
    dict ``{"test": {group: {...}}, "overall": {...}, "prior": "validation residual covariance"}``
    """
    from deepmp_edge.core.promp import ProMPDistribution, condition

    val_in = {n: v for n, v in _inputs_of(data, onnx_path, split.val).items()}
    val_w = _run_ort_chunks(onnx_path, val_in)["weights"].astype(np.float64)
    cov = np.cov(val_w - data.weights[split.val], rowvar=False) + 1e-8 * np.eye(data.promp.n_weights)
    test_w = _run_ort_chunks(onnx_path, _inputs_of(data, onnx_path, split.test))["weights"].astype(np.float64)
    cond = np.stack(
        [condition(ProMPDistribution(w, cov, data.promp), 0.0, q, obs_var=1e-8).mean for w, q in zip(test_w, data.starts[split.test].astype(np.float64))]
    )
    m = group_metrics(weights_to_trajectory(cond, data.promp), data.truth[split.test], data.groups[split.test])
    m["prior"] = "predicted weights with the validation residual covariance, conditioned on q(0) = start"
    return m


def _inputs_of(data: TaskData, onnx_path: Path, idx: np.ndarray) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    names = [i.name for i in ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).get_inputs()]
    src = {"image": data.images, "target": data.targets, "points": data.points, "start": data.starts}
    return {n: np.ascontiguousarray(src[n][idx], dtype=np.float32) for n in names}


def _update_manifest(zoo_dir: Path, model_id: str, card: dict) -> None:
    path = zoo_dir / "manifest.json"
    manifest = load_manifest(zoo_dir, check_signature=False) if path.is_file() else {"format": 1, "models": {}}
    manifest["models"][model_id] = card
    write_manifest(zoo_dir, manifest)
    if os.environ.get(SIGNING_KEY_ENV):  # a lab that trains on a trusted machine signs as it builds
        sign_manifest(zoo_dir, os.environ[SIGNING_KEY_ENV])


@dataclass(frozen=True)
class BuildOptions:
    """What :func:`build` trains with (CLI flags map onto these)."""

    seed: int = 0
    split: str = "random"
    epochs: int | None = None  # None: 150 RTP / 200 WPP as the paper
    ae_epochs: int = 60
    lr: float = 1e-3
    batch: int = 32
    patience: int = 30
    head_seconds: float | None = 240.0
    ae_seconds: float | None = 300.0
    threads: int = 2  # torch intra-op threads (1 leaves a core to others on a shared machine)
    split_seed: int | None = None  # seed of the split and the autoencoder (None: ``seed``); a seed sweep of the
    # heads keeps one split (the same test samples) and one frozen autoencoder and varies ``seed``

    @property
    def data_seed(self) -> int:
        """Seed of the split and of the autoencoder's training."""
        return self.seed if self.split_seed is None else int(self.split_seed)


def build(
    model: str,
    data: TaskData,
    opts: BuildOptions = BuildOptions(),
    zoo_dir: Path = ZOO_DIR,
    checkpoint_dir: Path = CHECKPOINT_DIR,
    on_epoch: Callable[[str, EpochReport], None] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """Train, export, verify and record ``model`` for ``data.task``; return its card.

    Raises
    ------
    ExportError
        onnx.checker fails or torch and onnxruntime differ by more than :data:`PARITY_TOL`.
    """
    task = data.task
    if model not in MODELS[task]:
        raise ValueError(f"model: {model!r} is not trained for task {task} (have {', '.join(MODELS[task])})")
    zoo_dir, checkpoint_dir = Path(zoo_dir), Path(checkpoint_dir)
    model_id = f"{model}-{task}"
    split = make_split(opts.split, data.groups, data.paths, opts.data_seed)
    epochs = opts.epochs or (150 if task == "rtp" else 200)
    ae_cfg = TrainConfig(epochs=opts.ae_epochs, batch=16, lr=opts.lr, patience=10, max_seconds=opts.ae_seconds, seed=opts.data_seed, eval_batch=32,
                         threads=opts.threads)
    head_cfg = TrainConfig(epochs=epochs, batch=opts.batch, lr=opts.lr, patience=opts.patience, max_seconds=opts.head_seconds, seed=opts.seed,
                           threads=opts.threads)

    t0 = time.perf_counter()
    log(f"autoencoder ae-{task}")
    ae, ae_info = train_autoencoder(data, split, ae_cfg, checkpoint_dir, (lambda r: on_epoch(f"ae-{task}", r)) if on_epoch else None)
    log(f"training {model_id}")
    graph, res = train_head(model, data, ae, split, head_cfg, (lambda r: on_epoch(model_id, r)) if on_epoch else None)
    graph.eval()

    # export and check
    zoo_dir.mkdir(parents=True, exist_ok=True)
    # everything is written under temporary names and moved into place just before the manifest
    # is updated, so a reader never sees a new file with an old card (a false tamper alarm)
    onnx_final = zoo_dir / f"{model_id}.onnx"
    onnx_path = zoo_dir / f".{model_id}.onnx.tmp"
    test_in = graph_inputs(graph, data, split.test)
    export_graph(graph, {k: v[:2] for k, v in test_in.items()}, onnx_path)
    parity_max, parity_per, parity_scale = _parity_chunks(graph, onnx_path, test_in)
    if not parity_ok(parity_per, parity_scale):
        raise ExportError(f"{onnx_path}: onnxruntime differs from torch beyond {PARITY_TOL:.0e} ({parity_per}, magnitudes {parity_scale})")

    # metrics of what the robot runs: the ONNX graph on the held-out test set
    outs = _run_ort_chunks(onnx_path, test_in)
    truth = data.truth[split.test]
    metrics = group_metrics(outs["trajectory"].astype(np.float64), truth, data.groups[split.test])
    if model == "ddmp":
        w_pred = trajectory_to_weights(outs["trajectory"].astype(np.float64), data.promp)
    else:
        w_pred = outs["weights"].astype(np.float64)
    resid = w_pred - data.weights[split.test]
    residual_cov = np.cov(resid, rowvar=False)

    # golden inputs and (torch) outputs
    g_idx = split.test[:N_GOLDEN]
    g_in = graph_inputs(graph, data, g_idx)
    g_out = torch_outputs(graph, g_in)
    golden_dir = zoo_dir / "golden"
    golden_dir.mkdir(exist_ok=True)
    golden_final = golden_dir / f"{model_id}.npz"
    golden_path = golden_dir / f".{model_id}.tmp.npz"
    arrays = {f"in_{k}": v for k, v in g_in.items() if k != "image"}
    arrays["in_image"] = data.images_u8[g_idx]
    arrays.update({f"out_{k}": v for k, v in g_out.items()})
    np.savez_compressed(golden_path, **arrays)

    # checkpoint for the torch side of `verify`
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"model": model, "task": task, "promp": data.promp.to_json(), "dmp": data.dmp.to_json(), "state_dict": graph.state_dict()},
        checkpoint_dir / f"{model_id}.pt",
    )

    out_example = torch_outputs(graph, {k: v[:2] for k, v in test_in.items()})
    card = {
        "file": onnx_final.name,
        "sha256": sha256_file(onnx_path),
        "size_bytes": onnx_path.stat().st_size,
        "opset": OPSET,
        "model": model,
        "task": task,
        "parameters": int(sum(p.numel() for p in graph.head.parameters())),
        "inputs": [_io_spec(k, v) for k, v in test_in.items()],
        "outputs": [_io_spec(k, v) if v.ndim > 1 else {"name": k, "shape": ["batch"], "dtype": "float32"} for k, v in out_example.items()],
        ("dmp" if model == "ddmp" else "promp"): (data.dmp if model == "ddmp" else data.promp).to_dict(),
        "preprocess_version": PREPROCESS_VERSION,
        "intrinsics": D435I.to_dict(),
        "extrinsics": camera_extrinsics().tolist(),
        "training": {
            "generator_version": data.meta.get("generator_version"),
            "dataset": data.meta.get("dataset"),
            "dataset_seed": data.meta.get("dataset_seed"),
            "dataset_fingerprint": data.meta["fingerprint"],
            "seed": opts.seed,
            "split_seed": opts.data_seed,
            "sizes": split.sizes(),
            "split": split.name,
            "epochs_max": epochs,
            "epochs_run": res.epochs_run,
            "best_epoch": res.best_epoch,
            "stopped": res.stopped,
            "patience": opts.patience,
            "time_cap_s": opts.head_seconds,
            "best_val_rmse": res.best_val,
            "lr": opts.lr,
            "batch": opts.batch,
            "optimizer": "Adam",
            "loss": "trajectory RMSE through the " + ("DMP rollout map" if model == "ddmp" else "ProMP basis matrix"),
            "wall_s": round(res.wall_s, 1),
            "curve": _curve(res),
            "autoencoder": {k: v for k, v in ae_info.items() if k != "ood"},
        },
        "residual_cov": residual_cov.tolist(),
        "residual_space": "ProMP weights (" + ("fit of the d-DMP rollouts" if model == "ddmp" else "network output") + " minus ground truth), test split",
        "ood": {"threshold": ae_info["ood"]["threshold"], "percentile": ae_info["ood"]["percentile"]},
        "metrics": metrics,
        "golden": {"file": f"golden/{golden_final.name}", "sha256": sha256_file(golden_path), "n": int(len(g_idx))},
        "parity_max_abs": parity_max,
        "parity_per_output": parity_per,
        "parity_rule": f"per output: max abs <= {PARITY_TOL:g} x max(1, max |output|) on the {len(split.test)} test samples",
        "departures": DEPARTURES[model] + " Autoencoder: " + DEPARTURES["ae"],
        "build_wall_s": round(time.perf_counter() - t0, 1),
    }
    if model == "ddmp":
        card["promp"] = data.promp.to_dict()  # the weight space of residual_cov
    if task == "wpp":
        from deepmp_edge.core.preprocess import target_width

        card["target_encoding"] = {"name": data.target_encoding, "width": target_width(data.target_encoding),
                                   "function": "deepmp_edge.core.preprocess.target_tensor"}
    card["promp_fit"] = promp_fit_summary(data)
    if model != "ddmp":  # d-DMP rolls out from the start state already
        card["metrics_start_conditioned"] = start_conditioned_metrics(onnx_path, data, split)
    embed_card(onnx_path, model_id, card)  # the file carries its card; sets sha256 and size
    os.replace(onnx_path, onnx_final)
    os.replace(golden_path, golden_final)
    _update_manifest(zoo_dir, model_id, card)
    write_model_card(zoo_dir)
    log(f"{model_id}: test AveMSE {metrics['overall']['ave_mse']:.5f} rad^2, AveED {metrics['overall']['ave_ed_mm']:.1f} mm, parity {parity_max:.1e}")
    return card


# ----------------------------------------------------------------------------------------------
# the torch side of verify


def checkpoint_graph(path: str | Path) -> ZooGraph:
    """Rebuild a trained :class:`ZooGraph` from its checkpoint (``weights_only`` loading)."""
    ck = torch.load(path, weights_only=True)
    sd = ck["state_dict"]
    promp = ProMPConfig.from_json(ck["promp"])
    dmp = DMPConfig.from_dict(json.loads(ck["dmp"]))
    model, task = ck["model"], ck["task"]
    if model == "ddmp":
        tdim = int(sd["head.dense.0.weight"].shape[1]) - 64
        head = build_head(model, task, dmp.n_params, sd["head.mean"].numpy(), sd["head.std"].numpy(),
                          target_dim=max(tdim, 2))
        tmap = dmp_map(dmp)
    else:
        mean = sd.get("head.mean")
        tdim = int(sd["head.dense.0.weight"].shape[1]) - 64 if "head.dense.0.weight" in sd else 2
        head = build_head(model, task, promp.n_weights, None if mean is None else mean.numpy(),
                          target_dim=max(tdim, 2))
        tmap = promp_map(promp)
    graph = ZooGraph(Autoencoder(), head, tmap)
    graph.load_state_dict(sd)
    return graph.eval()


def torch_parity(model_id: str, zoo_dir: Path = ZOO_DIR, checkpoint_dir: Path = CHECKPOINT_DIR) -> tuple[float, bool] | None:
    """(largest |onnxruntime - torch| on the golden inputs, within :func:`parity_ok`), or None
    without a checkpoint."""
    from deepmp_edge.io.zoo import load_golden

    path = Path(checkpoint_dir) / f"{model_id}.pt"
    if not path.is_file():
        return None
    card = load_manifest(zoo_dir)["models"][model_id]
    inputs, _ = load_golden(card, zoo_dir)
    worst, per, scale = parity(checkpoint_graph(path), Path(zoo_dir) / card["file"], inputs)
    return worst, parity_ok(per, scale)
