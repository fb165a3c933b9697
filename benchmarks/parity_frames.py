"""The frames of benchmarks/perception_parity.py and perception_stages_parity.py, on any clone.

Each set is read from ``data/`` where it is (the frames behind benchmarks/results/perception.md:
data/rtp-rgbd, data/gate-extra, data/heldout/rtp-rgbd, data/shift/rtp-rgbd); a set that is absent
is simulated once by the project's generator (:func:`deepmp_edge.sim.generate`, the files of
``deepmp-edge dataset generate``) with the seed and size of :data:`SETS` into ``$PARITY_FRAMES``
(default ``<tmp>/deepmp-parity-frames``). The 180 non-phantom frames (bench.ood's
``non_phantom_frames(30, 9001, look)``, 'train' and 'plain' looks) are kept there as nonph.npz.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data"
CACHE = Path(os.environ.get("PARITY_FRAMES", Path(tempfile.gettempdir()) / "deepmp-parity-frames"))
#: set -> (folder under data/, and for a set that is absent: generator seed, samples, domain)
SETS = {"rtp": ("rtp-rgbd", 62001, 40, "train"), "extra": ("gate-extra", 62002, 40, "train"),
        "heldout": ("heldout/rtp-rgbd", 62003, 20, "train"), "shift": ("shift/rtp-rgbd", 62004, 20, "shift")}


def folder(k: str) -> Path:
    """The rtp-rgbd folder of set ``k``: data/'s, else the generated one (made on first use)."""
    name, seed, samples, domain = SETS[k]
    if (DATA / name / "color_img").is_dir():
        return DATA / name
    out = CACHE / name
    if not (out / "color_img").is_dir():
        from deepmp_edge.sim import generate

        print(f"{DATA / name} absent: generating {samples} frames (seed {seed}, {domain}) into {out}", flush=True)
        generate("rtp-rgbd", out, seed=seed, samples=samples, overwrite=True, domain=domain)
    return out


def nonphantom() -> dict:
    """The non-phantom frames: {'rgb': (180, H, W, 3) uint8, 'depth': (180, H, W), 'kinds': (180,)}."""
    path = CACHE / "nonph.npz"
    if not path.is_file():
        from deepmp_edge.bench.ood import non_phantom_frames

        rgb, dep, kinds = [], [], []
        for look in ("train", "plain"):
            for kind, frames in non_phantom_frames(30, 9001, look).items():
                for r, d in frames:
                    rgb.append(r), dep.append(d), kinds.append(kind + "/" + look)
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, rgb=np.array(rgb), depth=np.array(dep), kinds=np.array(kinds))
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def frame_ids(every: int = 1) -> list[tuple[str, str]]:
    """(set, frame name) of every frame, the non-phantom ones last (their index as the name)."""
    out = [(k, f[:-4]) for k in SETS for f in sorted(os.listdir(folder(k) / "color_img"))]
    out += [("nonph", str(i)) for i in range(len(nonphantom()["rgb"]))]
    return out[::every]


_NONPH: dict = {}


def load(k: str, i: str) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i`` of set ``k``: (rgb (H, W, 3) uint8 in RGB order, depth (H, W) m), unvalidated."""
    if k == "nonph":
        if not _NONPH:
            _NONPH.update(nonphantom())
        return _NONPH["rgb"][int(i)], _NONPH["depth"][int(i)]
    import cv2

    base = folder(k)
    return cv2.imread(str(base / "color_img" / f"{i}.png"))[..., ::-1].copy(), np.load(base / "depth" / f"{i}.npy")
