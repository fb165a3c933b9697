"""Domain randomisation of generator 2.0: what varies from scene to scene, and the held-out domain.

A :class:`Domain` holds the ranges every scene parameter is drawn from (uniform unless stated);
:func:`draw_scene` draws one :class:`SceneDraw` (phantom shape and appearance, the camera's true
pose and lens, the renderer's sensor effects, distractor boxes). Two domains exist:

``train``
    The training domain: phantom size, height, asymmetry/ptosis (front and back semi-axes
    differ) and nipple; areola size, tone and contrast, with 10 % of phantoms one-colour
    silicone (no areola); skin tone and mottling; per-frame camera pose jitter (the wrist camera's
    repeatability and mount flex, sd 0.2 degrees and 1 mm) around the calibrated pose; one of four
    lenses with small radial distortion; D435i depth artefacts (occlusion band, flying pixels,
    holes, silicone depth bias 0-2 mm); the gripper's finger tips in half the frames; an arm's
    shadow in 30 %; up to two low distractor boxes on the table away from the phantom.
``shift``
    The held-out domain (``dataset generate --domain shift``): every parameter listed in
    :data:`SHIFTED` is drawn *outside* the training range (larger or smaller phantoms, flatter or
    taller domes, stronger ptosis, larger areolas, darker skin, a systematic camera
    calibration error of 1.5-3 degrees and 5-10 mm, stronger lens distortion, larger silicone
    bias, more holes, more and taller distractors, darker arm shadows).

The nominal (calibrated) camera pose is what a dataset records as ``extrinsics``; the true pose
the frame was rendered from is in each sample's meta (``camera.true_extrinsics``), so the
calibration error is known to the evaluation but not to the runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import Box, RenderStyle

__all__ = ["Domain", "DOMAINS", "SHIFTED", "SceneDraw", "draw_scene", "perturb_extrinsics", "in_range"]

Interval = tuple[float, float]
#: Parameters drawn outside the training range in the shift domain (name -> meta key).
SHIFTED = (
    "semi_a", "height", "back_ratio", "areola_radius", "skin_r", "calib_rot_deg", "calib_trans",
    "distortion_k1", "silicone_bias", "hole_scale", "n_distractors", "arm_shadow",
)


@dataclass(frozen=True)
class Domain:
    """Ranges of the scene parameters. A tuple of intervals means: uniform over their union.

    Lengths in metres, angles in degrees (the camera) or radians (the phantom yaw jitter).
    """

    name: str
    semi_a: tuple[Interval, ...] = ((0.064, 0.080),)
    semi_b_ratio: Interval = (0.88, 1.0)
    back_ratio: tuple[Interval, ...] = ((0.90, 1.25),)
    height: tuple[Interval, ...] = ((0.046, 0.064),)
    nipple_height: Interval = (0.0035, 0.006)
    nipple_sigma: Interval = (0.0038, 0.0052)
    areola_radius: tuple[Interval, ...] = ((0.012, 0.022),)
    areola_contrast: Interval = (0.35, 1.0)
    p_no_areola: float = 0.1
    skin_r: tuple[Interval, ...] = ((0.70, 0.90),)
    skin_g_ratio: Interval = (0.66, 0.76)
    skin_b_ratio: Interval = (0.50, 0.62)
    skin_texture: Interval = (0.0, 0.06)
    subsurface: Interval = (0.0, 0.4)
    jitter_rot_deg: float = 0.2
    jitter_trans: float = 0.001
    calib_rot_deg: tuple[Interval, ...] = ((0.0, 0.0),)
    calib_trans: tuple[Interval, ...] = ((0.0, 0.0),)
    lenses_k1: tuple[float, ...] = (-0.02, -0.005, 0.01, 0.025)
    distortion_k2: float = 0.0
    silicone_bias: tuple[Interval, ...] = ((0.0, 0.002),)
    flying_pixels: Interval = (0.0, 0.3)
    hole_scale: tuple[Interval, ...] = ((0.8, 1.5),)
    p_shadow_band: float = 1.0
    p_gripper: float = 0.5
    p_arm_shadow: float = 0.3
    arm_shadow: tuple[Interval, ...] = ((0.15, 0.45),)
    n_distractors: tuple[int, ...] = (0, 0, 1, 2)
    distractor_height: Interval = (0.01, 0.04)
    wpp_pose_jitter: float = 0.012
    wpp_yaw_jitter: float = 0.10

    def training_range(self, name: str) -> tuple[float, float]:
        """The hull [min, max] of a shifted parameter's range in this domain."""
        if name == "distortion_k1":
            k = np.abs(self.lenses_k1)
            return float(k.min()), float(k.max())
        if name == "n_distractors":
            return float(min(self.n_distractors)), float(max(self.n_distractors))
        iv = getattr(self, name)
        return float(min(a for a, _ in iv)), float(max(b for _, b in iv))


#: The two domains (see the module docstring).
DOMAINS: dict[str, Domain] = {
    "train": Domain("train"),
    "shift": Domain(
        "shift",
        semi_a=((0.056, 0.061), (0.083, 0.088)),
        back_ratio=((1.30, 1.45),),
        height=((0.036, 0.042), (0.068, 0.074)),
        areola_radius=((0.025, 0.030),),
        areola_contrast=(0.35, 1.0),
        p_no_areola=0.3,
        skin_r=((0.45, 0.62),),
        calib_rot_deg=((1.5, 3.0),),
        calib_trans=((0.005, 0.010),),
        lenses_k1=(-0.08, -0.06, 0.06, 0.08),
        silicone_bias=((0.003, 0.006),),
        hole_scale=((2.0, 3.0),),
        p_gripper=1.0,
        p_arm_shadow=1.0,
        arm_shadow=((0.55, 0.75),),
        n_distractors=(3, 4),
        distractor_height=(0.03, 0.07),
    ),
}


def _u(rng: np.random.Generator, iv) -> float:
    """Uniform over an interval or over the union of intervals (weighted by their lengths)."""
    if isinstance(iv[0], (int, float)):
        return float(rng.uniform(iv[0], iv[1]))
    lengths = np.array([b - a for a, b in iv], float)
    p = lengths / lengths.sum() if lengths.sum() > 0 else np.full(len(iv), 1.0 / len(iv))
    a, b = iv[int(rng.choice(len(iv), p=p))]
    return float(rng.uniform(a, b))


def in_range(value: float, iv, tol: float = 1e-12) -> bool:
    """True when ``value`` lies in the interval (or union of intervals) ``iv``."""
    ivs = (iv,) if isinstance(iv[0], (int, float)) else iv
    return any(a - tol <= value <= b + tol for a, b in ivs)


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(axis_angle))
    if th < 1e-15:
        return np.eye(3)
    k = axis_angle / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def perturb_extrinsics(ext: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """base <- camera transform moved by a rotation vector ``rot`` (rad) and ``trans`` (m), both
    in the camera frame: the true pose of a camera whose calibration says ``ext``."""
    out = np.array(ext, float)
    delta = np.eye(4)
    delta[:3, :3] = _rotation(np.asarray(rot, float))
    delta[:3, 3] = trans
    return out @ delta


@dataclass(frozen=True)
class SceneDraw:
    """One drawn scene: the phantom, the true camera pose and lens, the sensor effects, clutter.

    ``params`` records every drawn value under the names of :data:`SHIFTED` (and more) for the
    sample's meta.
    """

    phantom: Phantom
    true_extrinsics: np.ndarray
    style: RenderStyle
    distractors: tuple[Box, ...]
    params: dict = field(default_factory=dict)

    def meta(self) -> dict:
        return {"domain_params": {k: (round(v, 8) if isinstance(v, float) else v) for k, v in self.params.items()},
                "style": self.style.to_dict(),
                "distractors": [{"x": b.x, "y": b.y, "yaw": b.yaw, "size": list(b.size), "colour": list(b.colour)}
                                for b in self.distractors],
                "camera": {"true_extrinsics": np.round(self.true_extrinsics, 10).tolist(),
                           "distortion": list(self.style.distortion)}}


def draw_phantom(rng: np.random.Generator, dom: Domain, x: float, y: float, yaw: float,
                 base_half: float | None = None) -> tuple[Phantom, dict]:
    """A phantom of ``dom``'s shapes and looks at pose (x, y, yaw)."""
    semi_a = _u(rng, dom.semi_a)
    semi_b = semi_a * _u(rng, dom.semi_b_ratio)
    back = _u(rng, dom.back_ratio)
    if base_half is not None:  # the dome has to stay on its plate
        semi_a = min(semi_a, base_half)
        semi_b = min(semi_b, base_half)
        back = min(back, base_half / semi_a)
    height = _u(rng, dom.height)
    contrast = 0.0 if rng.random() < dom.p_no_areola else _u(rng, dom.areola_contrast)
    skin_r = _u(rng, dom.skin_r)
    skin = (skin_r, skin_r * _u(rng, dom.skin_g_ratio), skin_r * _u(rng, dom.skin_b_ratio))
    tone = tuple(float(t) for t in np.clip(np.array([0.62, 0.45, 0.40]) * rng.uniform(0.85, 1.15, 3), 0.2, 0.95))
    ph = Phantom(float(x), float(y), float(yaw), semi_a=semi_a, semi_b=semi_b, height=height,
                 nipple_height=_u(rng, dom.nipple_height), nipple_sigma=_u(rng, dom.nipple_sigma),
                 areola_radius=_u(rng, dom.areola_radius), semi_a_back=semi_a * back, areola_contrast=contrast,
                 areola_tone=tone, base_half=base_half, skin=skin)
    return ph, {"semi_a": semi_a, "back_ratio": back, "height": height, "areola_radius": ph.areola_radius,
                "areola_contrast": contrast, "skin_r": skin_r}


def draw_scene(rng: np.random.Generator, dom: Domain, phantom: Phantom, ext: np.ndarray, params: dict,
               calibration: tuple[np.ndarray, np.ndarray] | None = None) -> SceneDraw:
    """Camera, sensor effects and distractors around an already drawn ``phantom``.

    ``calibration`` is the systematic (rotation vector, translation) error of the dataset's
    camera calibration (shift domain); per-frame jitter is added on top.
    """
    p = dict(params)
    rot_err = np.zeros(3) if calibration is None else np.asarray(calibration[0], float)
    trans_err = np.zeros(3) if calibration is None else np.asarray(calibration[1], float)
    rot = rot_err + rng.normal(0.0, np.radians(dom.jitter_rot_deg), 3)
    trans = trans_err + rng.normal(0.0, dom.jitter_trans, 3)
    p["calib_rot_deg"] = float(np.degrees(np.linalg.norm(rot_err)))
    p["calib_trans"] = float(np.linalg.norm(trans_err))
    k1 = float(dom.lenses_k1[int(rng.integers(len(dom.lenses_k1)))])
    p["distortion_k1"] = abs(k1)
    bias = _u(rng, dom.silicone_bias)
    holes = _u(rng, dom.hole_scale)
    shadow = _u(rng, dom.arm_shadow) if rng.random() < dom.p_arm_shadow else 0.0
    p.update(silicone_bias=bias, hole_scale=holes, arm_shadow=shadow)
    style = RenderStyle(
        skin_texture=_u(rng, dom.skin_texture), subsurface=_u(rng, dom.subsurface), distortion=(k1, dom.distortion_k2),
        silicone_bias=bias, shadow_band=bool(rng.random() < dom.p_shadow_band), flying_pixels=_u(rng, dom.flying_pixels),
        hole_scale=holes, gripper=bool(rng.random() < dom.p_gripper), arm_shadow=shadow,
    )
    n_box = int(dom.n_distractors[int(rng.integers(len(dom.n_distractors)))])
    boxes = []
    for _ in range(40):
        if len(boxes) == n_box:
            break
        r = rng.uniform(phantom.footprint_radius + 0.06, phantom.footprint_radius + 0.16)
        a = rng.uniform(0, 2 * np.pi)
        bx, by = phantom.x + r * np.cos(a), phantom.y + r * np.sin(a)
        if np.hypot(bx, by) < 0.3:  # keep the robot's own footprint clear
            continue
        size = (rng.uniform(0.03, 0.08), rng.uniform(0.03, 0.08), _u(rng, dom.distractor_height))
        if any(np.hypot(bx - b.x, by - b.y) < 0.09 for b in boxes):
            continue
        colour = tuple(float(c) for c in rng.uniform(0.1, 0.9, 3))
        boxes.append(Box(float(bx), float(by), float(rng.uniform(0, np.pi)), size, colour))
    p["n_distractors"] = len(boxes)
    return SceneDraw(phantom=phantom, true_extrinsics=perturb_extrinsics(ext, rot, trans), style=style,
                     distractors=tuple(boxes), params=p)


def dataset_calibration(seed: int, dom: Domain) -> tuple[np.ndarray, np.ndarray] | None:
    """The dataset-wide camera calibration error of ``dom`` (None when its range is zero)."""
    lo_r, hi_r = dom.training_range("calib_rot_deg")
    lo_t, hi_t = dom.training_range("calib_trans")
    if hi_r == 0 and hi_t == 0:
        return None
    rng = np.random.default_rng([int(seed), 4242])
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    tr = rng.normal(size=3)
    tr /= np.linalg.norm(tr)
    return ax * np.radians(_u(rng, dom.calib_rot_deg)), tr * _u(rng, dom.calib_trans)
