"""A loaded dataset as network inputs: the one preprocessing of :mod:`deepmp_edge.core.preprocess`.

:func:`prepare` turns a dataset (``deepmp_edge.sim.load_dataset``) into a :class:`TaskData`
(images, encoded WPP targets, point clouds, start states, ProMP and DMP fits of the demos);
:func:`promp_fit_summary` says how well the zoo's ProMP represents the demonstrations.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core import dmp as dmp_mod
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.dmp import DMPConfig
from deepmp_edge.core.preprocess import NIPPLE_ENCODINGS, image_tensor, point_cloud, resize_image, target_tensor
from deepmp_edge.core.promp import ProMPConfig, fit_weights, phase, weights_to_trajectory
from deepmp_edge.core.robot import HOME
from deepmp_edge.io.zoo import TASK_DATASET, TASK_MODELS

__all__ = ["MODELS", "TaskData", "prepare", "promp_fit_rmse", "promp_fit_summary"]

MODELS = TASK_MODELS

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
    keypoints : (B, 2) float32 pixel of the demonstration's target (RTP: the nipple) in the 256x256
        image, or None (a training-only label of the keypoint architecture's auxiliary loss)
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
    keypoints: np.ndarray | None = None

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
    first sample for WPP. ``target_encoding`` (:data:`preprocess.TARGET_ENCODINGS`) is recorded in
    the card; those of :data:`preprocess.NIPPLE_ENCODINGS` need each sample's ``nipple_pixel_256``
    (generated meta).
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
        if target_encoding in NIPPLE_ENCODINGS:
            if any(m is None or "nipple_pixel_256" not in m for m in ds.meta):
                raise ValueError(f"dataset: the {target_encoding} encoding needs every sample's meta nipple_pixel_256")
            nipples = np.array([m["nipple_pixel_256"] for m in ds.meta], dtype=float)
        targets = target_tensor(ds.targets, target_encoding, nipples)
    points = None
    if task == "rtp" and getattr(ds, "depth", None) is not None:
        ext = camera_extrinsics()
        points = np.stack([point_cloud(d, D435I, ext) for d in ds.depth])
    keypoints = _target_pixels_256(ds) if task == "rtp" else None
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
        keypoints=keypoints,
    )


def _target_pixels_256(ds: object) -> np.ndarray | None:
    """Each RTP sample's target (nipple) pixel (meta ``target_pixel``, full-resolution image) moved
    into the 256x256 network image (area resize: u' = (u + 0.5) 256 / W - 0.5); None when a meta lacks it."""
    metas = getattr(ds, "meta", None) or []
    if len(metas) != len(ds.images) or any(not m or "target_pixel" not in m for m in metas):
        return None
    out = np.empty((len(metas), 2))
    for i, (m, im) in enumerate(zip(metas, ds.images)):
        h, w = np.asarray(im).shape[:2]
        u, v = (float(x) for x in m["target_pixel"])
        out[i] = ((u + 0.5) * 256.0 / w - 0.5, (v + 0.5) * 256.0 / h - 0.5)
    return out.astype(np.float32)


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
