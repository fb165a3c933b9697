"""Write the simulated RTP-RGBD, WPP and RTP-RGB datasets in the paper's layout.

Every sample draws from its own generator seeded by (seed, kind, index), so a dataset is a pure
function of (name, seed, samples) and :data:`GENERATOR_VERSION`. The directory is written in a
temporary sibling and renamed into place at the end: a failure leaves nothing half-written.

Choices (recorded in ``dataset.json``):

- RTP-RGBD: the phantom centre (the nipple) uniform in its region's disc, yaw uniform; draws
  whose phantom would leave the camera's view (4 px margin) are redrawn, which trims the part of
  region D beyond y = -0.29 m.
- WPP: the four fixed configurations of :data:`demos.WPP_CONFIGURATIONS`; each trial has its own
  rendering (lighting and noise vary between trials of one configuration).
- RTP-RGB: the phantom stands on a square silicone base plate (17 cm side, 12 mm thick); the
  target is the plate's top corner at the phantom frame's (+x, +y). Yaw is drawn within +-30
  degrees so that corner stays identifiable (the plate is square); the phantom is placed
  uniformly where the whole plate is in view.
- Point clouds: the depth image back-projected every 4th pixel (camera optical frame, metres)
  with RGB in [0, 1], float32.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..camera import D435I, camera_extrinsics, depth_to_points, project, transform_points
from ..preprocess import IMAGE_SIZE, draw_target, resize_image
from ..robot import CONTACT_FRAME, HOME, forward_kinematics
from .demos import RTP_REGIONS, WPP_CONFIGURATIONS, Demo, rtp_demo, wpp_demo, wpp_phantom
from .layout import ROMAN
from .render import render
from .scene import Phantom

__all__ = ["GENERATOR_VERSION", "PAPER_SIZES", "SampleSpec", "plan", "generate", "allocate"]

#: Bump when any generated file changes for the same (name, seed, samples).
GENERATOR_VERSION = "1.0"
PAPER_SIZES = {"rtp-rgbd": 545, "wpp": 868, "rtp-rgb": 500}
_KIND_CODE = {"rtp-rgbd": 1, "wpp": 2, "rtp-rgb": 3}
WPP_TRIALS = 31
POINTCLOUD_STRIDE = 4
RGB_BASE_HALF = 0.085
_MARGIN_PX = 4


@dataclass(frozen=True)
class SampleSpec:
    """One sample to generate: its id, index (seeds its generator) and group."""

    id: str
    index: int
    group: str
    path: int | None = None
    trial: int | None = None


def allocate(total: int, weights: list[float]) -> list[int]:
    """Split ``total`` over groups proportionally to ``weights`` (largest remainders), giving
    every group at least one sample while ``total`` allows it."""
    w = np.asarray(weights, float)
    k = len(w)
    if total >= k:
        base = np.ones(k, int)
        rest = total - k
        share = w / w.sum() * total - 1.0
        share = np.maximum(share, 0.0)
        share = share / share.sum() * rest if share.sum() > 0 else np.full(k, rest / k)
    else:
        base = np.zeros(k, int)
        share = w / w.sum() * total
    fl = np.floor(share).astype(int)
    out = base + fl
    left = total - out.sum()
    order = np.argsort(-(share - fl), kind="stable")
    out[order[:left]] += 1
    return out.tolist()


def plan(name: str, samples: int | None = None) -> list[SampleSpec]:
    """The samples of dataset ``name`` (paper sizes by default), spread over all groups."""
    if name not in PAPER_SIZES:
        raise ValueError(f"name: expected one of {sorted(PAPER_SIZES)}, got {name!r}")
    total = PAPER_SIZES[name] if samples is None else int(samples)
    if total < 1:
        raise ValueError(f"samples: expected >= 1, got {samples}")
    specs: list[SampleSpec] = []
    if name == "rtp-rgbd":
        counts = allocate(total, [r.count for r in RTP_REGIONS.values()])
        for letter, n in zip(RTP_REGIONS, counts):
            for k in range(n):
                specs.append(SampleSpec(f"{letter}_{k + 1:03d}", len(specs), letter))
    elif name == "wpp":
        # cells ordered path-major so that a few samples still cover every configuration
        cells = [(c, p) for p in range(1, 8) for c in range(1, 5)]
        counts = allocate(total, [WPP_TRIALS] * len(cells))
        for (c, p), n in sorted(zip(cells, counts)):
            for k in range(n):
                specs.append(SampleSpec(f"{c}_{p}_{k + 1:03d}", len(specs), ROMAN[c - 1], p, k + 1))
    else:
        specs = [SampleSpec(f"{k + 1:03d}", k, "all") for k in range(total)]
    return specs


def _rng(seed: int, name: str, spec: SampleSpec) -> np.random.Generator:
    # keyed by the id (not the running index) so a sample does not change with the set's size
    key = [int(b) for b in spec.id.encode()]
    return np.random.default_rng(np.random.SeedSequence([int(seed), _KIND_CODE[name], *key]))


def _in_view(points: np.ndarray, ext_inv: np.ndarray) -> bool:
    uv = project(transform_points(ext_inv, points), D435I)
    return bool(np.all(np.isfinite(uv)) and np.all(uv >= _MARGIN_PX)
                and np.all(uv[:, 0] <= D435I.width - 1 - _MARGIN_PX) and np.all(uv[:, 1] <= D435I.height - 1 - _MARGIN_PX))


def _outline(ph: Phantom) -> np.ndarray:
    """Points bounding the phantom's image: its edge ellipse (or plate corners) and apex."""
    if ph.base_half is not None:
        c = ph.corners()
        return np.concatenate([c, c * [1, 1, 0], ph.nipple[None]])
    th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    xy = np.column_stack([ph.semi_a * np.cos(th), ph.semi_b * np.sin(th)]) @ ph.rotation.T + [ph.x, ph.y]
    return np.concatenate([np.column_stack([xy, np.zeros(len(th))]), ph.nipple[None]])


def _rtp_phantom(rng: np.random.Generator, region: str, ext_inv: np.ndarray) -> Phantom:
    reg = RTP_REGIONS[region]
    for _ in range(1000):
        r, a = reg.radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        ph = Phantom(reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a), rng.uniform(-np.pi, np.pi))
        if _in_view(_outline(ph), ext_inv):
            return ph
    raise RuntimeError(f"region {region}: no phantom pose fits in the camera view")


def _rgb_phantom(rng: np.random.Generator, ext_inv: np.ndarray) -> Phantom:
    for _ in range(1000):
        ph = Phantom(rng.uniform(0.30, 0.66), rng.uniform(-0.33, 0.17), rng.uniform(-np.pi / 6, np.pi / 6),
                     base_half=RGB_BASE_HALF)
        if _in_view(_outline(ph), ext_inv):
            return ph
    raise RuntimeError("rtp-rgb: no phantom pose fits in the camera view")


def _quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of rotation matrices (T, 3, 3), w >= 0."""
    m = rot
    tr = np.trace(m, axis1=1, axis2=2)
    q = np.empty((len(m), 4))
    for i in range(len(m)):
        r = m[i]
        if tr[i] > 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        else:
            k = int(np.argmax(np.diag(r)))
            j, l = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[k, k] - r[j, j] - r[l, l])
            v = np.empty(4)
            v[k] = 0.25 * s
            v[j] = (r[j, k] + r[k, j]) / s
            v[l] = (r[l, k] + r[k, l]) / s
            v[3] = (r[l, j] - r[j, l]) / s
            q[i] = v
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _r(a: np.ndarray, digits: int = 8) -> list:
    return np.round(np.asarray(a, float), digits).tolist()


def _write_json(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(obj, separators=(",", ":")))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def _pixel(point: np.ndarray, ext_inv: np.ndarray, intr=D435I) -> list:
    return project(transform_points(ext_inv, point[None]), intr)[0].tolist()


def _demo_meta(demo: Demo) -> dict:
    return {
        "contact_position": _r(demo.contact_position),
        "contact_axis": _r(demo.contact_axis),
        "contact_error_m": round(demo.contact_error, 8),
        "start_position": _r(demo.start),
        "indentation_m": round(demo.indentation, 8),
        "rate_hz": round(demo.rate_hz, 6),
        "n_samples": int(len(demo.q)),
        "ee_frame": CONTACT_FRAME,
    }


def _sample(name: str, spec: SampleSpec, seed: int, root: Path, ext: np.ndarray, ext_inv: np.ndarray) -> dict:
    """Generate and write one sample; returns its summary for ``dataset.json``."""
    rng = _rng(seed, name, spec)
    common = {"id": spec.id, "kind": name, "seed": int(seed), "generator_version": GENERATOR_VERSION,
              "intrinsics": D435I.to_dict(), "extrinsics": _r(ext, 10), "home": _r(HOME, 10)}
    if name == "rtp-rgbd":
        ph = _rtp_phantom(rng, spec.group, ext_inv)
        frame = render(ph, rng)
        demo = rtp_demo(ph, rng)
        q = np.round(demo.q, 8)
        pos, rot = forward_kinematics(q)
        pts, px = depth_to_points(frame.depth, D435I, stride=POINTCLOUD_STRIDE)
        cols = frame.rgb[px[:, 1], px[:, 0]].astype(np.float32) / 255.0
        cloud = np.concatenate([pts.astype(np.float32), cols], axis=1)
        _write_png(root / "color_img" / f"{spec.id}.png", frame.rgb)
        np.save(root / "depth" / f"{spec.id}.npy", frame.depth)
        np.save(root / "pointclouds" / f"{spec.id}.npy", cloud)
        _write_json(root / "trajectories" / f"{spec.id}.json", {
            "joint_position": q.tolist(),
            "base_to_eef_position": _r(pos),
            "ee_pose_wrt_base": _r(np.concatenate([pos, _quat_xyzw(rot)], axis=1)),
            "time_from_start": _r(demo.time, 6),
        })
        meta = {**common, "region": spec.group, "phantom": ph.to_dict(), "nipple": _r(ph.nipple),
                "target": _r(demo.target), "target_pixel": _pixel(ph.nipple, ext_inv),
                **_demo_meta(demo), "light": frame.light}
    elif name == "wpp":
        ph = wpp_phantom(spec.group)
        frame = render(ph, rng)
        demo = wpp_demo(ph, spec.path, rng)
        q = np.round(demo.q, 8)
        pos, _ = forward_kinematics(q)
        uv = _pixel(demo.target, ext_inv, D435I.scaled(IMAGE_SIZE, IMAGE_SIZE))
        img = draw_target(resize_image(frame.rgb), np.array(uv))
        _write_png(root / "img_resized" / f"{spec.id}.png", img)
        _write_json(root / "trajectories" / f"{spec.id}.json", {
            "joint_position": q.tolist(),
            "image_2d_point_resized_end": [round(uv[0], 6), round(uv[1], 6)],
            "base_to_eef_position": _r(pos),
            "time_from_start": _r(demo.time, 6),
        })
        meta = {**common, "configuration": spec.group, "path": spec.path, "trial": spec.trial,
                "phantom": ph.to_dict(), "nipple": _r(ph.nipple), "target": _r(demo.target),
                "target_pixel_256": [round(uv[0], 6), round(uv[1], 6)],
                "target_pixel": _pixel(demo.target, ext_inv), **_demo_meta(demo), "light": frame.light}
    else:
        ph = _rgb_phantom(rng, ext_inv)
        frame = render(ph, rng)
        demo = rtp_demo(ph, rng, landmark="corner")
        q = np.round(demo.q, 8)
        pos, rot = forward_kinematics(q)
        tf = np.tile(np.eye(4), (len(q), 1, 1))
        tf[:, :3, :3], tf[:, :3, 3] = rot, pos
        fingers = np.full((len(q), 2), 0.01)  # the two finger joints (m), as the real recordings carry 9
        _write_png(root / "color_img" / f"{spec.id}.png", frame.rgb)
        _write_json(root / "trajectories" / f"{spec.id}.json", {
            "joint_position": np.concatenate([q, fingers], axis=1).tolist(),
            "transf_matrix": _r(tf),
            "time_from_start": _r(demo.time, 6),
        })
        meta = {**common, "region": "all", "phantom": ph.to_dict(), "nipple": _r(ph.nipple),
                "target": _r(demo.target), "target_pixel": _pixel(demo.target, ext_inv),
                **_demo_meta(demo), "light": frame.light}
    _write_json(root / "meta" / f"{spec.id}.json", meta)
    return {"n": int(len(demo.q)), "error": demo.contact_error}


_FOLDERS = {
    "rtp-rgbd": ("color_img", "depth", "pointclouds", "trajectories", "meta"),
    "wpp": ("img_resized", "trajectories", "meta"),
    "rtp-rgb": ("color_img", "trajectories", "meta"),
}


def generate(
    name: str,
    out_dir: str | Path,
    seed: int = 0,
    samples: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Generate dataset ``name`` into the new directory ``out_dir``.

    Parameters
    ----------
    name : {'rtp-rgbd', 'wpp', 'rtp-rgb'}
    out_dir : path of the dataset directory to create (must not exist, or be empty, unless
        ``overwrite``)
    seed : int
    samples : int, optional
        Number of samples (default: the paper's 545 / 868 / 500), spread over all regions,
        configurations and paths proportionally (at least one each while possible).
    progress : callable(done, total), optional
        Called after every sample.

    Returns
    -------
    path : the written directory
    """
    specs = plan(name, samples)
    out = Path(out_dir)
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"out_dir: {out} already exists and is not empty (pass overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        for f in _FOLDERS[name]:
            (tmp / f).mkdir(parents=True)
        ext = camera_extrinsics()
        ext_inv = np.linalg.inv(ext)
        lengths, errors = [], []
        for k, spec in enumerate(specs):
            res = _sample(name, spec, seed, tmp, ext, ext_inv)
            lengths.append(res["n"])
            errors.append(res["error"])
            if progress is not None:
                progress(k + 1, len(specs))
        counts: dict[str, int] = {}
        for s in specs:
            counts[s.group] = counts.get(s.group, 0) + 1
        info = {
            "kind": name,
            "generator_version": GENERATOR_VERSION,
            "seed": int(seed),
            "n_samples": len(specs),
            "counts": counts,
            "image_size": [IMAGE_SIZE, IMAGE_SIZE] if name == "wpp" else [D435I.height, D435I.width],
            "ee_frame": CONTACT_FRAME,
            "quaternion_order": "xyzw",
            "pointcloud_frame": "camera_optical" if name == "rtp-rgbd" else None,
            "pointcloud_stride": POINTCLOUD_STRIDE if name == "rtp-rgbd" else None,
            "trajectory_length": {"min": int(min(lengths)), "max": int(max(lengths)),
                                  "mean": round(float(np.mean(lengths)), 3)},
            "contact_error_m": {"mean": round(float(np.mean(errors)), 8), "max": round(float(np.max(errors)), 8)},
            "intrinsics": D435I.to_dict(),
            "extrinsics": _r(ext, 10),
        }
        if name == "wpp":
            info["configurations"] = {c: list(p) for c, p in WPP_CONFIGURATIONS.items()}
        _write_json(tmp / "dataset.json", info)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
