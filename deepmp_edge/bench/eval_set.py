"""The test samples ``bench accuracy`` scores every method on (:class:`EvalSet`), and the data behind them.

:func:`load_task_dataset` finds (or generates) the task's dataset; :func:`build_eval_set` gathers
the test samples of a split with what every method needs: 256x256 images, the ProMP ground truth,
the start states, the home RGB-D frames and their collision scenes (WPP samples carry no depth:
one frame per configuration is rendered for the phantom recorded in their meta).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.preprocess import NIPPLE_ENCODINGS, image_tensor, point_cloud, resize_image, target_tensor
from deepmp_edge.core.promp import ProMPConfig, fit_weights, weights_to_trajectory
from deepmp_edge.core.robot import HOME
from deepmp_edge.core.splits import Split
from deepmp_edge.io.inputs import read_depth
from deepmp_edge.io.zoo import TASK_DATASET, ZooError
from deepmp_edge.safety import SceneError, scene_from_depth
from deepmp_edge.sim import generate, load_dataset
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene

__all__ = ["EvalSet", "Log", "QUICK_SAMPLES", "QUICK_SEED", "build_eval_set", "load_task_dataset", "pick",
           "wpp_home_frames"]

Log = Callable[[str], None]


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
                if target_encoding in NIPPLE_ENCODINGS:
                    ms = self.meta[s]
                    if any(m is None or "nipple_pixel_256" not in m for m in ms):
                        raise ZooError(f"target: the {target_encoding} encoding needs the samples' nipple pixels (meta)")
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
        key = id(self.depth[i]) if self.depth[i] is not None else None
        if key not in self._scenes:
            if self.depth[i] is None:
                self._scenes[key] = None
            else:
                try:
                    self._scenes[key] = scene_from_depth(self.depth[i], D435I, camera_extrinsics())
                except SceneError as exc:
                    self._scenes[key] = str(exc)
        return self._scenes[key]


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
    name = TASK_DATASET[task]
    path = Path(data_root) / name
    fresh = quick and not path.is_dir()
    if fresh:
        path, seed = Path(data_root) / "quick" / name, QUICK_SEED
    if not path.is_dir():
        log(f"generating the {name} dataset into {path} (seed {seed}) ...")
        generate(name, path, seed=seed, samples=QUICK_SAMPLES[task] if fresh else None)
    return load_dataset(path, config, load_depth=False), fresh


def pick(test: np.ndarray, n: int | None) -> np.ndarray:
    if n is None or len(test) <= n:
        return np.asarray(test)
    return np.asarray(test)[np.unique(np.linspace(0, len(test) - 1, n).round().astype(int))]


def wpp_home_frames(ds, index: np.ndarray, seed: int) -> tuple[list, list, str]:
    """One rendered home RGB-D frame per distinct phantom recorded in the samples' meta.

    Generator 2 draws a phantom per sample (shape, look, a pose jitter around the
    configuration's pose), so the frame is rendered for each sample's own phantom; samples that
    share a phantom (generator 1: one per configuration) share the frame.
    """
    cache: dict[str, tuple] = {}
    rgb, depth = [], []
    for i in index:
        m = ds.meta[i]
        if not m or "phantom" not in m:
            rgb.append(None)
            depth.append(None)
            continue
        g = json.dumps(m["phantom"], sort_keys=True)
        if g not in cache:
            rng = np.random.default_rng([int(seed), 7, sum(map(ord, str(ds.groups[i]))), len(cache)])
            cache[g] = render_scene(Phantom.from_dict(m["phantom"]), rng)
        rgb.append(cache[g][0])
        depth.append(cache[g][1])
    note = (
        f"WPP samples have no depth: a home RGB-D frame rendered with deepmp_edge.sim.render_scene (nominal camera) "
        f"for each sample's phantom recorded in its meta ({len(cache)} frames)"
    )
    return rgb, depth, note


def build_eval_set(ds, task: str, split: Split, config: ProMPConfig, n_samples: int | None = None) -> EvalSet:
    """Gather the test samples of ``split`` (or ``n_samples`` of them, evenly spread)."""
    idx = pick(split.test, n_samples)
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
        rgb, depth, note = wpp_home_frames(ds, idx, split.seed)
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
