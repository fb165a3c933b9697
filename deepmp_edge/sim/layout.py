"""The paper's on-disk dataset layouts: writer helpers and the reader (generated or real).

Layouts (``docs/facts.md`` section 3)::

    RTP-RGB   color_img/NNN.png (480x640)   trajectories/NNN.json {joint_position (T, >=7), transf_matrix (T, 4, 4)}
    RTP-RGBD  color_img/ID.png (480x640)    depth/ID.npy (480, 640) float metres, 0 = invalid
              pointclouds/ID.npy (P, 6) XYZRGB
              trajectories/ID.json {joint_position (T, 7), base_to_eef_position (T, 3),
                                    ee_pose_wrt_base (T, 7): xyz + quaternion (x, y, z, w)}
    WPP       img_resized/ID.png (256x256, target disk drawn)
              trajectories/ID.json {joint_position (T, 7), image_2d_point_resized_end (u, v)}

with ids ``A_001`` (RTP-RGBD: region letter, number) and ``C_P_NNN`` (WPP: configuration 1-4,
path 1-7, trial). Generated sets add ``meta/ID.json`` (ground truth) and ``dataset.json``
(kind, generator version, seed, counts); the reader treats both as optional, so real recordings
load the same way. Every failure is a :class:`DatasetError` naming the offending file; ``.npy``
files are read with :func:`deepmp_edge.io.files.load_npy` (never unpickled).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepmp_edge.core.promp import ProMPConfig, fit_weights, weights_to_trajectory
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.files import load_image, load_npy

__all__ = [
    "DatasetError",
    "Dataset",
    "KINDS",
    "ROMAN",
    "detect_kind",
    "load_dataset",
    "load_pointcloud",
    "read_trajectory",
    "dataset_ids",
]

KINDS = ("rtp-rgbd", "wpp", "rtp-rgb")
ROMAN = ("I", "II", "III", "IV")
RTP_SHAPE = (480, 640)
WPP_SHAPE = (256, 256)
_WPP_ID = re.compile(r"^([1-4])_([1-7])_(\d+)$")
_RTP_ID = re.compile(r"^([A-Za-z])_(\d+)$")


class DatasetError(InputError):
    """A dataset directory or one of its files is missing, inconsistent or malformed."""


@dataclass
class Dataset:
    """A demonstration dataset loaded for training and evaluation (batch first everywhere).

    Attributes
    ----------
    kind : str
        'rtp-rgbd', 'wpp' or 'rtp-rgb'.
    ids : list of str
        Sample ids, sorted.
    images : array, shape (B, H, W, 3), uint8
        RGB as stored (480x640 for RTP, 256x256 for WPP).
    depth : array, shape (B, 480, 640), float32, or None
        Metres, 0 = invalid (RTP-RGBD only; None when not loaded).
    trajectories : list of arrays (T_i, 7)
        Raw joint trajectories, variable length.
    weights : array, shape (B, 7 * N)
        Ridge ProMP fit of each trajectory with ``config``.
    resampled : array, shape (B, T, 7)
        ``weights_to_trajectory(weights)``: the ground truth of every metric.
    targets : array, shape (B, 2), float32, or None
        WPP target pixel (u, v) in the 256x256 image.
    groups : array of str, shape (B,)
        Region 'A'..'D' (RTP-RGBD), configuration 'I'..'IV' (WPP), 'all' (RTP-RGB).
    paths : array of int, shape (B,), or None
        WPP wedge path 1..7.
    meta : list of dict or None
        Parsed ``meta/ID.json`` (None where absent).
    config : ProMPConfig
    root : Path or None
        The directory it was read from (for lazy point-cloud loading).
    info : dict
        Parsed ``dataset.json`` (empty when absent).
    """

    kind: str
    ids: list[str]
    images: np.ndarray
    depth: np.ndarray | None
    trajectories: list[np.ndarray]
    weights: np.ndarray
    resampled: np.ndarray
    targets: np.ndarray | None
    groups: np.ndarray
    paths: np.ndarray | None
    meta: list[dict | None]
    config: ProMPConfig
    root: Path | None = None
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, index: np.ndarray) -> "Dataset":
        """The samples at ``index`` (int indices or a boolean mask), same config."""
        idx = np.arange(len(self))[np.asarray(index)]
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Dataset(
            kind=self.kind, ids=[self.ids[i] for i in idx], images=self.images[idx], depth=pick(self.depth),
            trajectories=[self.trajectories[i] for i in idx], weights=self.weights[idx],
            resampled=self.resampled[idx], targets=pick(self.targets), groups=self.groups[idx],
            paths=pick(self.paths), meta=[self.meta[i] for i in idx], config=self.config, root=self.root,
            info=self.info,
        )

    def pointcloud(self, i: int) -> np.ndarray:
        """Stored point cloud of sample ``i``: (P, 6) float32 XYZRGB (RTP-RGBD only)."""
        if self.kind != "rtp-rgbd" or self.root is None:
            raise DatasetError(f"{self.kind} dataset has no point clouds")
        return load_pointcloud(self.root / "pointclouds" / f"{self.ids[i]}.npy")


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise DatasetError(f"{what} file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _num(path: Path, key: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: '{key}' is not a numeric array") from None
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DatasetError(f"{path}: '{key}' expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{path}: '{key}' contains NaN or infinite values")
    return arr


def read_trajectory(path: str | Path, kind: str) -> tuple[np.ndarray, dict]:
    """Joint trajectory (T, 7) of a trajectory JSON and the parsed JSON; errors name the file.

    RTP-RGB files may carry more than 7 columns (fingers): the first 7 are the arm.
    """
    p = Path(path)
    data = _read_json(p, "trajectory")
    if "joint_position" not in data:
        raise DatasetError(f"{p}: missing key 'joint_position'")
    q = _num(p, "joint_position", data["joint_position"], (None, None))
    if q.shape[1] < 7 or (kind != "rtp-rgb" and q.shape[1] != 7):
        want = ">= 7" if kind == "rtp-rgb" else "7"
        raise DatasetError(f"{p}: 'joint_position' expected {want} columns, got {q.shape[1]}")
    if len(q) < 2:
        raise DatasetError(f"{p}: 'joint_position' expected at least 2 samples, got {len(q)}")
    q = q[:, :7]
    n = len(q)
    if kind == "rtp-rgbd":
        for key, cols in (("base_to_eef_position", 3), ("ee_pose_wrt_base", 7)):
            if key in data:
                _num(p, key, data[key], (n, cols))
    elif kind == "rtp-rgb" and "transf_matrix" in data:
        _num(p, "transf_matrix", data["transf_matrix"], (n, 4, 4))
    elif kind == "wpp":
        if "image_2d_point_resized_end" not in data:
            raise DatasetError(f"{p}: missing key 'image_2d_point_resized_end'")
        uv = _num(p, "image_2d_point_resized_end", np.ravel(data["image_2d_point_resized_end"]), (2,))
        if np.any(uv < -0.5) or np.any(uv > WPP_SHAPE[0] - 0.5):
            raise DatasetError(f"{p}: 'image_2d_point_resized_end' {uv.tolist()} lies outside the 256x256 image")
    return q, data


def load_pointcloud(path: str | Path) -> np.ndarray:
    """A stored point cloud (P, 6) XYZRGB as float32; errors name the file."""
    p = Path(path)
    try:
        arr = load_npy(p, what="point cloud")
    except InputError as exc:
        raise DatasetError(str(exc)) from None
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != 6:
        raise DatasetError(f"{p}: expected a numeric (N, 6) XYZRGB array, got {arr.dtype} {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{p}: contains NaN or infinite values")
    return arr.astype(np.float32, copy=False)


def _load_depth(path: Path) -> np.ndarray:
    try:
        arr = load_npy(path, what="depth")
    except InputError as exc:
        raise DatasetError(str(exc)) from None
    if arr.dtype.kind not in "fiu" or arr.shape != RTP_SHAPE:
        raise DatasetError(f"{path}: expected a numeric {RTP_SHAPE} depth image, got {arr.dtype} {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{path}: depth contains NaN or infinite values (use 0 for invalid pixels)")
    if np.any(arr < 0):
        raise DatasetError(f"{path}: depth contains negative values")
    if arr.dtype.kind in "iu":  # RealSense raw units: millimetres
        return (arr.astype(np.float32) / 1000.0).astype(np.float32)
    return arr.astype(np.float32, copy=False)


def _load_image(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        img = load_image(path)
    except InputError as exc:
        raise DatasetError(str(exc)) from None
    if img.shape[:2] != shape:
        raise DatasetError(f"{path}: expected a {shape[1]}x{shape[0]} image, got {img.shape[1]}x{img.shape[0]}")
    return img


def detect_kind(root: str | Path) -> str:
    """The dataset kind of a directory, from ``dataset.json`` or else from its sub-folders."""
    r = Path(root)
    if not r.is_dir():
        raise DatasetError(f"dataset directory not found: {r}")
    if not (r / "trajectories").is_dir():
        raise DatasetError(f"{r / 'trajectories'}: missing folder (not a dataset directory?)")
    if (r / "img_resized").is_dir():
        by_layout = "wpp"
    elif (r / "depth").is_dir():
        by_layout = "rtp-rgbd"
    elif (r / "color_img").is_dir():
        by_layout = "rtp-rgb"
    else:
        raise DatasetError(f"{r}: no image folder (color_img/ or img_resized/)")
    info_path = r / "dataset.json"
    if info_path.is_file():
        kind = _read_json(info_path, "dataset").get("kind")
        if kind != by_layout:
            raise DatasetError(f"{info_path}: kind {kind!r} does not match the layout ({by_layout})")
    return by_layout


def _stems(folder: Path, suffix: str) -> set[str]:
    if not folder.is_dir():
        raise DatasetError(f"{folder}: missing folder")
    return {p.stem for p in folder.iterdir() if p.suffix == suffix and not p.name.startswith(".")}


def dataset_ids(root: str | Path, kind: str) -> list[str]:
    """Sorted sample ids after checking every folder holds exactly the same ids."""
    r = Path(root)
    ids = _stems(r / "trajectories", ".json")
    if not ids:
        raise DatasetError(f"{r / 'trajectories'}: no trajectory files")
    image_dir = "img_resized" if kind == "wpp" else "color_img"
    folders = [(image_dir, ".png")]
    if kind == "rtp-rgbd":
        folders += [("depth", ".npy"), ("pointclouds", ".npy")]
    for name, suffix in folders:
        other = _stems(r / name, suffix)
        missing, extra = sorted(ids - other), sorted(other - ids)
        if missing:
            raise DatasetError(f"{r / name / (missing[0] + suffix)}: file not found ({len(missing)} id(s) without one)")
        if extra:
            raise DatasetError(f"{r / name / (extra[0] + suffix)}: no matching trajectories/{extra[0]}.json")
    for i in ids:
        if kind == "wpp" and not _WPP_ID.match(i):
            raise DatasetError(f"{r / 'trajectories' / (i + '.json')}: WPP id {i!r} is not configuration_path_trial")
        if kind == "rtp-rgbd" and not _RTP_ID.match(i):
            raise DatasetError(f"{r / 'trajectories' / (i + '.json')}: RTP-RGBD id {i!r} is not REGION_NNN")
    return sorted(ids)


def load_dataset(path: str | Path, config: ProMPConfig, *, load_depth: bool = True) -> Dataset:
    """Load a dataset directory (generated or real) in the paper's layout.

    Parameters
    ----------
    path : directory with ``trajectories/`` and the kind's image folder
    config : ProMPConfig
        Weight space of ``weights`` and ``resampled``.
    load_depth : bool
        Read the RTP-RGBD depth images (about 1.2 MB each); False leaves ``depth`` None.

    Raises
    ------
    DatasetError
        Missing file or folder, mismatched ids, wrong shape, NaN, pickled ``.npy``, bad JSON;
        the message names the file.
    """
    root = Path(path)
    kind = detect_kind(root)
    ids = dataset_ids(root, kind)
    info = _read_json(root / "dataset.json", "dataset") if (root / "dataset.json").is_file() else {}
    shape = WPP_SHAPE if kind == "wpp" else RTP_SHAPE
    image_dir = root / ("img_resized" if kind == "wpp" else "color_img")
    images = np.empty((len(ids), *shape, 3), dtype=np.uint8)
    depth = np.empty((len(ids), *RTP_SHAPE), dtype=np.float32) if (kind == "rtp-rgbd" and load_depth) else None
    trajs, targets, groups, paths, meta = [], [], [], [], []
    meta_dir = root / "meta"
    for i, sid in enumerate(ids):
        q, data = read_trajectory(root / "trajectories" / f"{sid}.json", kind)
        trajs.append(q)
        images[i] = _load_image(image_dir / f"{sid}.png", shape)
        if depth is not None:
            depth[i] = _load_depth(root / "depth" / f"{sid}.npy")
        m = _read_json(meta_dir / f"{sid}.json", "meta") if (meta_dir / f"{sid}.json").is_file() else None
        meta.append(m)
        if kind == "wpp":
            targets.append(np.ravel(data["image_2d_point_resized_end"]).astype(np.float32))
            c, pth, _ = _WPP_ID.match(sid).groups()
            groups.append(ROMAN[int(c) - 1])
            paths.append(int(pth))
        elif kind == "rtp-rgbd":
            groups.append(_RTP_ID.match(sid).group(1).upper())
        else:
            groups.append("all")
    if kind == "rtp-rgbd":
        for sid in ids:  # check the point clouds' headers and contents
            load_pointcloud(root / "pointclouds" / f"{sid}.npy")
    weights = fit_weights(trajs, config)
    return Dataset(
        kind=kind,
        ids=ids,
        images=images,
        depth=depth,
        trajectories=trajs,
        weights=weights,
        resampled=weights_to_trajectory(weights, config),
        targets=np.stack(targets) if kind == "wpp" else None,
        groups=np.array(groups),
        paths=np.array(paths, dtype=int) if kind == "wpp" else None,
        meta=meta,
        config=config,
        root=root,
        info=info,
    )
