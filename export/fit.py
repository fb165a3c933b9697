"""Training of a zoo entry's networks: the task's autoencoder (then frozen), and a head on it.

:func:`train_autoencoder` trains (or reuses the keyed checkpoint of) the autoencoder on the
training split and sets the OOD threshold; :func:`train_head` trains one head on the frozen
bottleneck (or the point cloud) through a trajectory loss of :mod:`deepmp_edge.export.losses`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from deepmp_edge.core.splits import Split

from deepmp_edge.export.losses import LOSSES, TaskSpaceLoss, TaskSpaceScales, dmp_map, mse, promp_map, trajectory_rmse
from deepmp_edge.core.promp import basis_matrix
from deepmp_edge.core.robot import CONTACT_FRAME, forward_kinematics
from deepmp_edge.export.end_ik import EndIK
from deepmp_edge.export.models import END_SCALE, Autoencoder, KeypointTrunk, ZooGraph, build_head
from deepmp_edge.export.prepare import TaskData
from deepmp_edge.export.train import EpochReport, TrainConfig, TrainResult, seed_everything, train

__all__ = ["OOD_PERCENTILE", "train_autoencoder", "train_head", "graph_inputs", "curve", "tensor"]

OOD_PERCENTILE = 99.5


def tensor(a: np.ndarray | None) -> torch.Tensor | None:
    """float32 contiguous torch tensor of ``a`` (None stays None)."""
    return None if a is None else torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


_t = tensor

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
    checkpoint_dir: Path,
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
        "curve": curve(res),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"key": json.dumps(key, sort_keys=True), "state_dict": ae.state_dict(), "info": json.dumps(info)}, path)
    return ae, info


def curve(res: TrainResult) -> dict:
    """The training curve for the card: per-epoch training and validation loss (4 significant digits)."""
    return {"train": [float(f"{a:.4g}") for a, _ in res.history], "val": [float(f"{b:.4g}") for _, b in res.history]}


# ----------------------------------------------------------------------------------------------
# heads


def _target_dim(data: TaskData) -> int:
    return 2 if data.targets is None else int(data.targets.shape[1])


def _start_repeated(data: TaskData, idx: np.ndarray) -> np.ndarray:
    """The start states of samples ``idx`` in the joint-major weight layout, (B, 7 N)."""
    return np.repeat(data.starts[idx].astype(np.float64), data.promp.n_basis, axis=1)


def end_point_stats(data: TaskData, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean start contact position (3,) and mean (end - start) contact motion / END_SCALE (3,) of the
    demos ``idx`` (the end-point architecture's centring and initial end bias)."""
    p0 = forward_kinematics(data.starts[idx].astype(np.float64), CONTACT_FRAME)[0]
    p_end = forward_kinematics(data.truth[idx, -1].astype(np.float64), CONTACT_FRAME)[0]
    return p0.mean(axis=0), (p_end - p0).mean(axis=0) / END_SCALE


def _graph(model: str, data: TaskData, ae: Autoencoder, split: Split, start_input: bool = False, keypoints: int = 0,
           endpoint: bool = False) -> ZooGraph:
    tr = split.train
    if keypoints and model not in ("cnn", "cnn_residual"):
        raise ValueError(f"{model}: the keypoint architecture is for the cnn and cnn_residual heads")
    if endpoint and not (start_input and model in ("cnn", "cnn_residual") and data.task == "wpp"):
        raise ValueError(f"{model}: the end-point architecture is for start-relative WPP cnn and cnn_residual heads (--start-input)")
    if start_input and model in ("cnn", "cnn_residual") and data.task == "wpp":
        mean = data.weights[tr].mean(axis=0) - _start_repeated(data, tr).mean(axis=0)
        ends = {}
        if endpoint:
            p0_mean, end_mean = end_point_stats(data, tr)
            ends = {"end_ik": EndIK(basis_matrix(data.promp)), "end_mean": end_mean, "p0_mean": p0_mean}
        head = build_head(model, data.task, data.promp.n_weights, mean, target_dim=_target_dim(data),
                          start_mean=data.starts[tr].mean(axis=0), keypoints=keypoints, **ends)
        tmap = promp_map(data.promp)
    elif model == "ddmp":
        mean = data.dmp_params[tr].mean(axis=0)
        std = data.dmp_params[tr].std(axis=0) + 1e-3
        head = build_head(model, data.task, data.dmp.n_params, mean, std, target_dim=_target_dim(data))
        tmap = dmp_map(data.dmp)
    else:
        head = build_head(model, data.task, data.promp.n_weights, data.weights[tr].mean(axis=0),
                          target_dim=_target_dim(data), keypoints=keypoints)
        tmap = promp_map(data.promp)
    for p in ae.parameters():
        p.requires_grad_(False)
    return ZooGraph(ae, head, tmap)


def _features(ae: Autoencoder, images: np.ndarray, chunk: int = 64) -> np.ndarray:
    ae.eval()
    with torch.no_grad():
        return np.concatenate([ae.encode(_t(images[s : s + chunk])).numpy() for s in range(0, len(images), chunk)])


#: Unit of the auxiliary keypoint loss: one bottleneck cell (8 image pixels) of the [-1, 1] grid.
KEYPOINT_CELL = 2.0 / 31.0


def _head_loss_fn(loss: str, n_samples: int, aux_keypoint: float = 0.0,
                  end_weight: float = 1.0) -> Callable[[ZooGraph, dict[str, torch.Tensor]], torch.Tensor]:
    """The head's training loss (:data:`export.losses.LOSSES`) as ``loss_fn(graph, batch)``.

    ``aux_keypoint`` > 0 (keypoint heads with a ``keypoint`` label in the batch) adds that weight
    times the RMS distance of the first keypoints from their labelled pixels, in bottleneck cells:
    a label (B, 2) supervises keypoint 0 (RTP: the nipple), a label (B, L, 2) keypoints 0 .. L-1
    (WPP: the nipple and the target).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    crit = TaskSpaceLoss(n_samples, TaskSpaceScales(end_weight=end_weight)) if loss == "task" else trajectory_rmse

    def fn(graph: ZooGraph, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        _, traj = graph.predict(batch.get("z"), batch.get("target"), batch.get("points"), batch.get("start"))
        total = crit(traj, batch["truth"])
        raw = getattr(graph.head, "last_raw", None)
        if raw is not None:  # end-point architecture: the weights before the IK steps are judged too, so the
            # steps stay small corrections (trained without it the raw end drifted 120-200 mm off and onnxruntime's
            # float32 rounding, amplified through two large Gauss-Newton steps, broke parity)
            total = total + crit(graph.traj_map(raw), batch["truth"])
        kp = getattr(graph.head, "last_keypoints", None)
        if aux_keypoint > 0 and kp is not None and "keypoint" in batch:
            lab = batch["keypoint"]
            lab = lab[:, None] if lab.dim() == 2 else lab  # [B, L, 2]
            err = ((kp[:, : lab.shape[1]] - lab) ** 2).sum(-1).mean()
            total = total + aux_keypoint * torch.sqrt(err + 1e-12) / KEYPOINT_CELL
        return total

    return fn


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
    if getattr(graph.head, "kp", None) is not None and data.keypoints is not None:
        d["keypoint"] = _t(KeypointTrunk.pixel_to_grid(data.keypoints[idx]))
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
    loss: str = "joint",
    start_input: bool = False,
    keypoints: int = 0,
    aux_keypoint: float = 0.0,
    endpoint: bool = False,
    end_weight: float = 1.0,
) -> tuple[ZooGraph, TrainResult]:
    """Train head ``model`` on the frozen bottleneck (or point cloud) through the trajectory loss
    ``loss`` ('joint' or 'task', :data:`export.losses.LOSSES`); ``start_input``: a start-relative
    WPP CNN head (:class:`export.models.CNNHead`); ``keypoints`` > 0: the keypoint architecture
    (:class:`export.models.KeypointTrunk`), ``aux_keypoint`` the weight of its auxiliary loss on
    the training labels ``data.keypoints``; ``endpoint``: the end-point architecture
    (:class:`export.end_ik.EndIK`); ``end_weight``: the task loss's weight of the end term."""
    seed_everything(cfg.seed, cfg.threads)
    graph = _graph(model, data, ae, split, start_input, keypoints, endpoint)
    if aux_keypoint > 0 and keypoints and data.keypoints is None:
        raise ValueError("aux_keypoint: the dataset has no target pixels (meta target_pixel) to supervise the keypoint with")
    z = None if graph.head.uses_points else _features(ae, data.images)
    res = train(
        graph,
        _head_loss_fn(loss, data.promp.n_samples, aux_keypoint, end_weight),
        _batch_dict(graph, data, z, split.train),
        _batch_dict(graph, data, z, split.val),
        cfg,
        on_epoch,
        parameters=graph.head.parameters(),
    )
    return graph, res
