"""Build one zoo entry: prepare the data, train (autoencoder first, frozen), export, verify, record.

:func:`build` runs the whole chain for one (model, task) and rewrites that model's card in
``zoo/manifest.json``. The steps live by concept: :mod:`deepmp_edge.export.prepare` (dataset ->
network inputs with the one preprocessing of :mod:`deepmp_edge.core.preprocess`),
:mod:`deepmp_edge.export.fit` (autoencoder and head training), :mod:`deepmp_edge.export.zoo_metrics`
(what the card reports of the ONNX graph). Checkpoints (for the torch side of ``deepmp-edge
verify``) go to ``checkpoints/`` (not committed).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.dmp import DMPConfig
from deepmp_edge.core.metrics import group_metrics
from deepmp_edge.core.preprocess import PREPROCESS_VERSION, target_width
from deepmp_edge.core.promp import ProMPConfig, basis_matrix, trajectory_to_weights
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.signing import SIGNING_KEY_ENV, sign_manifest
from deepmp_edge.io.zoo import TASK_DATASET, ZOO_DIR, load_golden, load_manifest, sha256_file

from deepmp_edge.export.fit import curve, graph_inputs, train_autoencoder, train_head
from deepmp_edge.export.end_ik import EndIK
from deepmp_edge.export.losses import LOSSES, TaskSpaceScales, dmp_map, promp_map
from deepmp_edge.export.model_card import write_model_card
from deepmp_edge.export.models import DEPARTURES, Autoencoder, ZooGraph, build_head
from deepmp_edge.export.onnx_export import OPSET, PARITY_TOL, ExportError, export_graph, parity, parity_ok, torch_outputs
from deepmp_edge.export.prepare import MODELS, TaskData, prepare, promp_fit_rmse, promp_fit_summary
from deepmp_edge.export.train import EpochReport, TrainConfig
from deepmp_edge.export.zoo_install import embed_card, write_manifest
from deepmp_edge.export.zoo_metrics import io_spec, parity_chunks, run_ort_chunks, start_conditioned_metrics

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

CHECKPOINT_DIR = Path(os.environ.get("DEEPMP_EDGE_CHECKPOINTS", Path(__file__).resolve().parent.parent / "checkpoints"))
N_GOLDEN = 3


def _update_manifest(zoo_dir: Path, model_id: str, card: dict) -> None:
    path = zoo_dir / "manifest.json"
    manifest = load_manifest(zoo_dir, check_signature=False) if path.is_file() else {"format": 1, "models": {}}
    manifest["models"][model_id] = card
    write_manifest(zoo_dir, manifest)
    if os.environ.get(SIGNING_KEY_ENV):  # a lab that trains on a trusted machine signs as it builds
        sign_manifest(zoo_dir, os.environ[SIGNING_KEY_ENV])


def _loss_text(loss: str, model: str) -> str:
    through = "through the " + ("DMP rollout map" if model == "ddmp" else "ProMP basis matrix")
    if loss == "task":
        sc = TaskSpaceScales()
        return (f"task space {through} and the Panda forward kinematics: (contact-position RMSE over {sc.steps} samples "
                f"+ final contact-position RMSE) / {sc.position_m * 1000:g} mm + finger-axis RMSE / {sc.axis:g} "
                f"+ joint RMSE / {sc.joint_rad:g} rad (export.losses.TaskSpaceLoss)")
    return "trajectory RMSE " + through


#: Head architectures of :class:`BuildOptions` (recorded in the card's ``training.architecture``).
ARCHITECTURES = ("paper", "keypoint", "endpoint")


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
    loss: str = "joint"  # head loss, :data:`export.losses.LOSSES`: the paper's joint RMSE or the task-space loss
    start_input: bool = False  # WPP CNN heads: the robot's start state as an input, the motion relative to it
    arch: str = "paper"  # CNN heads: "paper" (the reference trunk), "keypoint" (+ CoordConv soft-argmax keypoints) or
    # "endpoint" (start-relative WPP heads: + an end-point output and the in-graph IK steps of export.end_ik)
    keypoints: int = 2  # keypoints of the "keypoint" architecture
    aux_keypoint: float = 0.0  # weight of the auxiliary keypoint loss (keypoint 0 vs the labelled target pixel)
    end_weight: float = 1.0  # task loss: weight of the final contact-position term (export.losses.TaskSpaceScales)

    @property
    def n_keypoints(self) -> int:
        """Keypoints of the head (0 for the paper's architecture)."""
        if self.arch not in ARCHITECTURES:
            raise ValueError(f"arch: expected one of {', '.join(ARCHITECTURES)}, got {self.arch!r}")
        return self.keypoints if self.arch == "keypoint" else 0

    @property
    def endpoint(self) -> bool:
        """The end-point architecture (:class:`deepmp_edge.export.end_ik.EndIK`)."""
        return self.n_keypoints == 0 and self.arch == "endpoint"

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
    if opts.loss not in LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(LOSSES)}, got {opts.loss!r}")
    if opts.endpoint and not (task == "wpp" and opts.start_input and model in ("cnn", "cnn_residual")):
        raise ValueError(f"arch: endpoint is for start-relative WPP cnn and cnn_residual heads (--start-input), not {model}-{task}")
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
    graph, res = train_head(model, data, ae, split, head_cfg, (lambda r: on_epoch(model_id, r)) if on_epoch else None,
                            loss=opts.loss, start_input=opts.start_input, keypoints=opts.n_keypoints,
                            aux_keypoint=opts.aux_keypoint if opts.n_keypoints else 0.0, endpoint=opts.endpoint,
                            end_weight=opts.end_weight)
    graph.eval()

    # export and check
    zoo_dir.mkdir(parents=True, exist_ok=True)
    # everything is written under temporary names and moved into place just before the manifest
    # is updated, so a reader never sees a new file with an old card (a false tamper alarm)
    onnx_final = zoo_dir / f"{model_id}.onnx"
    onnx_path = zoo_dir / f".{model_id}.onnx.tmp"
    test_in = graph_inputs(graph, data, split.test)
    export_graph(graph, {k: v[:2] for k, v in test_in.items()}, onnx_path)
    parity_max, parity_per, parity_scale = parity_chunks(graph, onnx_path, test_in)
    if not parity_ok(parity_per, parity_scale):
        raise ExportError(f"{onnx_path}: onnxruntime differs from torch beyond {PARITY_TOL:.0e} ({parity_per}, magnitudes {parity_scale})")

    # metrics of what the robot runs: the ONNX graph on the held-out test set
    outs = run_ort_chunks(onnx_path, test_in)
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
        "inputs": [io_spec(k, v) for k, v in test_in.items()],
        "outputs": [io_spec(k, v) if v.ndim > 1 else {"name": k, "shape": ["batch"], "dtype": "float32"} for k, v in out_example.items()],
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
            "loss": _loss_text(opts.loss, model),
            "loss_name": opts.loss,
            "start_input": bool(graph.head.uses_start and model != "ddmp"),
            "architecture": opts.arch if (opts.n_keypoints or opts.endpoint) else "paper",
            **({"keypoints": opts.n_keypoints, "aux_keypoint_weight": opts.aux_keypoint} if opts.n_keypoints else {}),
            **({"end_ik": {"steps": graph.head.end_ik.steps, "damping": graph.head.end_ik.damping, "eps": graph.head.end_ik.eps}}
               if opts.endpoint else {}),
            **({"end_weight": opts.end_weight} if opts.end_weight != 1.0 else {}),
            "wall_s": round(res.wall_s, 1),
            "curve": curve(res),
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
        "departures": DEPARTURES[model] + (" " + DEPARTURES["keypoint"] if opts.n_keypoints else "")
        + (" " + DEPARTURES["endpoint"] if opts.endpoint else "") + " Autoencoder: " + DEPARTURES["ae"],
        "build_wall_s": round(time.perf_counter() - t0, 1),
    }
    if model == "ddmp":
        card["promp"] = data.promp.to_dict()  # the weight space of residual_cov
    if task == "wpp":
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
        start_mean = sd.get("head.start_mean")
        n_kp = int(sd["head.kp.heat.weight"].shape[0]) if "head.kp.heat.weight" in sd else 0
        endpoint = "head.end_out.weight" in sd
        extra = 64 + (0 if start_mean is None else 7) + 6 * n_kp + (3 if endpoint else 0)
        tdim = int(sd["head.dense.0.weight"].shape[1]) - extra if "head.dense.0.weight" in sd else 2
        head = build_head(model, task, promp.n_weights, None if mean is None else mean.numpy(),
                          target_dim=max(tdim, 2), start_mean=None if start_mean is None else start_mean.numpy(),
                          keypoints=n_kp, end_ik=EndIK.from_state(basis_matrix(promp), sd) if endpoint else None)
        tmap = promp_map(promp)
    graph = ZooGraph(Autoencoder(), head, tmap)
    graph.load_state_dict(sd)
    return graph.eval()


def torch_parity(model_id: str, zoo_dir: Path = ZOO_DIR, checkpoint_dir: Path = CHECKPOINT_DIR) -> tuple[float, bool] | None:
    """(largest |onnxruntime - torch| on the golden inputs, within :func:`parity_ok`), or None
    without a checkpoint."""
    path = Path(checkpoint_dir) / f"{model_id}.pt"
    if not path.is_file():
        return None
    card = load_manifest(zoo_dir)["models"][model_id]
    inputs, _ = load_golden(card, zoo_dir)
    worst, per, scale = parity(checkpoint_graph(path), Path(zoo_dir) / card["file"], inputs)
    return worst, parity_ok(per, scale)
