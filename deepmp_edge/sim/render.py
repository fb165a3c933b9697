"""CPU ray-caster of the palpation scene as the wrist RealSense D435i sees it.

Every pixel's ray (through :mod:`deepmp_edge.core.camera`'s pinhole model, so the renderer and the
runtime share one camera) is intersected with the table plane, the phantom's analytic height
field (ray marching then bisection) and any boxes (slab test); the nearest hit wins. Colour is
Lambertian with a randomised directional light, ambient term, a cast shadow of the phantom, a
weak specular sheen on the silicone, a procedural table texture, and camera effects (exposure,
white balance, vignetting, blur, sensor noise). Depth is the optical-axis distance with
D435i-like noise (standard deviation growing with z^2, 1 mm quantisation) and holes (steep or
discontinuous surfaces, dark surfaces, random speckle and blobs), 0 where invalid.

A :class:`RenderStyle` (generator 2.0's domain randomisation; all off by default, so the default
frame is the 1.x one) adds skin mottling, subsurface-like wrapped shading of the silicone, radial
lens distortion, the gripper's finger tips in view, a soft shadow cast by the arm, and the D435i's
depth artefacts: the stereo occlusion band beside foreground edges, flying pixels between the two
sides of an edge, more holes and a depth bias on silicone.

Pure numpy + OpenCV, vectorised; about 40-70 ms per 640x480 frame on one core. The rays and their
hits are in :mod:`deepmp_edge.sim.raycast`, the textures in :mod:`deepmp_edge.sim.textures`, the
depth sensor in :mod:`deepmp_edge.sim.depth_sensor`; this module shades and composes the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge.core.camera import D435I, Intrinsics, camera_extrinsics, pixel_rays
from deepmp_edge.sim.depth_sensor import sensor_depth
from deepmp_edge.sim.phantom import TABLE_HEIGHT, Phantom, phantom_albedo, surface_normal
from deepmp_edge.sim.raycast import (
    bbox_corners,
    camera_geometry,
    camera_rays,
    dome_height_field,
    intersect_box,
    intersect_dome,
    pixel_box,
)
from deepmp_edge.sim.textures import table_albedo, value_noise

__all__ = ["Box", "RenderOutput", "RenderStyle", "render", "render_scene", "distort_pixels", "LABEL_TABLE",
           "LABEL_PHANTOM", "LABEL_BASE", "LABEL_GRIPPER"]

LABEL_NONE, LABEL_TABLE, LABEL_PHANTOM, LABEL_BASE = -1, 0, 1, 2
LABEL_GRIPPER = -2


@dataclass(frozen=True)
class Box:
    """A yawed box standing on the table (clutter, or an out-of-distribution object).

    ``size`` is (length along the box's x, width along its y, height); ``colour`` linear RGB.
    """

    x: float
    y: float
    yaw: float = 0.0
    size: tuple[float, float, float] = (0.1, 0.1, 0.05)
    colour: tuple[float, float, float] = (0.2, 0.3, 0.6)
    z0: float = TABLE_HEIGHT


@dataclass(frozen=True)
class RenderStyle:
    """Appearance and sensor effects of one frame beyond the 1.x renderer (defaults: all off).

    Attributes
    ----------
    skin_texture : float
        Relative amplitude of the silicone's mottling (two scales of smooth noise).
    subsurface : float
        Wrap factor of the silicone's shading, 0 = Lambertian; light bleeds past the terminator
        as in a translucent material.
    distortion : (k1, k2)
        Radial (Brown-Conrady) distortion of the lens; the recorded intrinsics stay pinhole, so
        it is an unmodelled calibration error.
    silicone_bias : float
        Depth bias on the phantom (metres, positive reads too far: the projector's dot pattern
        scatters under the silicone's surface).
    shadow_band : bool
        The D435i's occlusion band: background pixels left of a foreground edge that the second
        imager cannot see (``baseline`` apart) are invalid.
    flying_pixels : float
        Fraction of depth-edge pixels given a depth between the two sides instead of a hole.
    hole_scale : float
        Multiplies the rates of random speckle and blob holes.
    gripper : bool
        The gripper's two finger tips in the lower part of the image (dark, no depth: closer
        than the minimum range).
    arm_shadow : float
        Darkness in [0, 1] of a soft shadow band cast by the arm across the scene (0: none).
    """

    skin_texture: float = 0.0
    subsurface: float = 0.0
    distortion: tuple[float, float] = (0.0, 0.0)
    silicone_bias: float = 0.0
    shadow_band: bool = False
    baseline: float = 0.050
    flying_pixels: float = 0.0
    hole_scale: float = 1.0
    gripper: bool = False
    arm_shadow: float = 0.0

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def distort_pixels(uv: np.ndarray, intr: Intrinsics, distortion: tuple[float, float]) -> np.ndarray:
    """Pinhole pixels (P, 2) -> where a lens with radial ``distortion`` (k1, k2) images them."""
    k1, k2 = distortion
    uv = np.asarray(uv, float)
    x, y = pixel_rays(uv[:, 0], uv[:, 1], intr)
    r2 = x * x + y * y
    f = 1.0 + k1 * r2 + k2 * r2 * r2
    return np.column_stack([intr.fx * x * f + intr.cx, intr.fy * y * f + intr.cy])


@dataclass
class RenderOutput:
    """A rendered frame: ``rgb`` uint8 (H, W, 3), ``depth`` float32 (H, W) metres (0 invalid),
    ``clean_depth`` float64 (H, W) noise-free depth (0 where nothing is hit), ``label`` int8
    (H, W): 0 table, 1 phantom dome, 2 phantom base plate, 3 + k the k-th box, -1 nothing."""

    rgb: np.ndarray
    depth: np.ndarray
    clean_depth: np.ndarray
    label: np.ndarray
    light: dict = field(default_factory=dict)


def render(
    phantom: Phantom | None,
    rng: np.random.Generator,
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    clutter: list[Box] | None = None,
    style: RenderStyle | None = None,
) -> RenderOutput:
    """Render one RGB-D frame of the scene (see :func:`render_scene`) with its ground truth.

    ``style`` adds generator 2.0's appearance and sensor effects (default: none)."""
    import cv2

    ext = camera_extrinsics() if extrinsics is None else np.asarray(extrinsics, float)
    if ext.shape != (4, 4) or not np.all(np.isfinite(ext)):
        raise ValueError(f"extrinsics: expected a finite (4, 4) transform, got shape {ext.shape}")
    ext = np.ascontiguousarray(ext, dtype=np.float64)
    st = RenderStyle() if style is None else style
    dist = (float(st.distortion[0]), float(st.distortion[1]))
    geo = camera_geometry(intr, ext.tobytes(), dist)
    rr = camera_rays(intr, dist)[1]
    pad = 2 if dist == (0.0, 0.0) else 2 + int(np.ceil(600 * (abs(dist[0]) + abs(dist[1]))))
    h, w = intr.height, intr.width
    o, d = geo["o"], geo["d"]
    boxes = list(clutter or [])
    n_plate = 0
    if phantom is not None and phantom.base_half is not None:
        boxes.insert(0, Box(phantom.x, phantom.y, phantom.yaw,
                            (2 * phantom.base_half, 2 * phantom.base_half, phantom.base_thickness),
                            tuple(np.asarray(phantom.skin) * 0.97), TABLE_HEIGHT))
        n_plate = 1

    t = geo["t_tab"].copy()
    hit_any = geo["tab"]
    label = np.where(hit_any, LABEL_TABLE, LABEL_NONE).astype(np.int8)
    normal = np.zeros((h * w, 3), dtype=np.float32)
    normal[:, 2] = 1.0
    if phantom is not None:
        r = phantom.max_semi
        idx = pixel_box(bbox_corners(phantom.x - r, phantom.x + r, phantom.y - r, phantom.y + r,
                                 phantom.base_top, phantom.top), ext, intr, pad)
        if idx is not None:
            t_d = intersect_dome(phantom, o, d[idx])
            m = t_d < t[idx]
            sel = idx[m]
            t[sel], label[sel] = t_d[m], LABEL_PHANTOM
            pts = o + t_d[m, None] * d[sel]
            normal[sel] = surface_normal(phantom, pts[:, 0], pts[:, 1])
    for k, box in enumerate(boxes):
        half = 0.5 * float(np.hypot(box.size[0], box.size[1]))
        idx = pixel_box(bbox_corners(box.x - half, box.x + half, box.y - half, box.y + half,
                                 box.z0, box.z0 + box.size[2]), ext, intr, pad)
        if idx is None:
            continue
        t_b, n_b = intersect_box(box, o, d[idx])
        m = t_b < t[idx]
        sel = idx[m]
        t[sel], normal[sel] = t_b[m], n_b[m]
        label[sel] = LABEL_BASE if k < n_plate else 3 + k - n_plate
    hit = np.isfinite(t)
    t[~hit] = 0.0
    obj = np.flatnonzero(label > LABEL_TABLE)  # pixels showing anything but the table
    pts_obj = o + t[obj, None] * d[obj]

    # albedo
    albedo = table_albedo(rng, geo, h, w)
    albedo[~hit] = 0.0
    skin_gain = rng.uniform(0.9, 1.08) * rng.uniform(0.96, 1.04, 3)
    lab_obj = label[obj]
    if phantom is not None:
        mp = lab_obj == LABEL_PHANTOM
        albedo[obj[mp]] = phantom_albedo(phantom, pts_obj[mp, 0], pts_obj[mp, 1]) * skin_gain
        if st.skin_texture > 0 and mp.any():
            mottle = value_noise(rng, (h, w), (30, 40)) + 0.5 * value_noise(rng, (h, w), (120, 160))
            albedo[obj[mp]] *= (1.0 + np.float32(st.skin_texture) * mottle.reshape(-1)[obj[mp]])[:, None]
    for k, box in enumerate(boxes):
        mb = lab_obj == (LABEL_BASE if k < n_plate else 3 + k - n_plate)
        albedo[obj[mb]] = np.asarray(box.colour) * (skin_gain if k < n_plate else 1.0)
    speckle = value_noise(rng, (h, w), (60, 80)).reshape(-1)
    albedo *= (1.0 + 0.02 * speckle)[:, None]

    # light: direction, intensity, ambient; cast shadow of the dome on what lies below it
    elev, azim = rng.uniform(np.radians(45), np.radians(80)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    inten, amb = rng.uniform(0.7, 1.0), rng.uniform(0.22, 0.38)
    lam = np.clip(normal @ light.astype(np.float32), 0.0, None)
    shade = np.ones(h * w, dtype=np.float32)
    if phantom is not None:
        reach = phantom.footprint_radius + phantom.top / np.tan(elev) + 0.01
        idx = pixel_box(bbox_corners(phantom.x - reach, phantom.x + reach, phantom.y - reach, phantom.y + reach,
                                 TABLE_HEIGHT, phantom.base_top), ext, intr, pad)
        if idx is not None:
            cand = idx[hit[idx] & (label[idx] != LABEL_PHANTOM)]
            p = o + t[cand, None] * d[cand]
            occl = np.zeros(len(cand), bool)
            for s in np.linspace(0.004, phantom.top / np.sin(elev), 14):
                q = p + s * light
                occl |= dome_height_field(phantom, q[:, 0], q[:, 1]) > q[:, 2]
            shade[cand[occl]] = 0.0
            shade = cv2.GaussianBlur(shade.reshape(h, w), (0, 0), 2.0).reshape(-1)
    if st.subsurface > 0 and phantom is not None:  # wrapped shading of the translucent silicone
        ph_px = label == LABEL_PHANTOM
        wrap = np.float32(st.subsurface)
        lam[ph_px] = np.clip((normal[ph_px] @ light.astype(np.float32) + wrap) / (1 + wrap), 0.0, None)
    if st.arm_shadow > 0:  # a soft band shadow of the arm across the frame
        ang = rng.uniform(0, np.pi)
        off = rng.uniform(-0.3, 0.3) * w
        vv, uu = np.mgrid[0:h:8, 0:w:8]  # smooth: computed on a coarse grid, then resized
        dist_px = (uu - w / 2) * np.cos(ang) + (vv - h / 2) * np.sin(ang) - off
        band = np.exp(-0.5 * (dist_px / rng.uniform(0.06 * w, 0.15 * w)) ** 2).astype(np.float32)
        band = cv2.resize(band, (w, h), interpolation=cv2.INTER_LINEAR)
        shade = shade * (1.0 - np.float32(st.arm_shadow) * band.reshape(-1))
    diffuse = amb + inten * lam * shade
    radiance = albedo * diffuse[:, None]
    if phantom is not None and len(obj):
        view = geo["view"][obj]
        half = light[None] + view
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = np.clip(np.einsum("pi,pi->p", normal[obj], half), 0, 1) ** 40 * (lab_obj == LABEL_PHANTOM)
        radiance[obj] += (rng.uniform(0.02, 0.08) * inten * shade[obj] * spec)[:, None]

    # camera: exposure, white balance, vignetting, optics blur, sensor noise, gamma
    gain = (rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3)).astype(np.float32)
    img = radiance.reshape(h, w, 3) * gain * (1.0 - np.float32(rng.uniform(0.1, 0.3)) * rr)[..., None]
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.5, 0.9))
    img = np.clip(img, 0.0, 1.0) ** np.float32(1 / 2.2) * np.float32(255.0)
    read = np.float32(rng.uniform(1.5, 3.5))
    img += rng.standard_normal(img.shape, dtype=np.float32) * (read + np.float32(0.02) * img)
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # depth: the D435i's noise, quantisation and holes
    clean = t.reshape(h, w)
    lum = (albedo.mean(axis=1) * diffuse).reshape(h, w)
    depth, valid = sensor_depth(clean, hit, label.reshape(h, w) == LABEL_PHANTOM, normal, geo["view"], lum, obj, rng, st,
                                intr)
    lab2 = label.reshape(h, w)
    if st.gripper:  # the two finger tips rising from the bottom edge: dark, closer than the min range
        mask = np.zeros((h, w), np.uint8)
        tip_h = int(rng.uniform(0.10, 0.18) * h)
        half = int(rng.uniform(0.035, 0.05) * w)
        for cu in (rng.uniform(0.28, 0.34) * w, rng.uniform(0.66, 0.72) * w):
            cu = int(cu)
            poly = np.array([[cu - half, h], [cu + half, h], [cu + int(0.7 * half), h - tip_h],
                             [cu - int(0.7 * half), h - tip_h]], np.int32)
            cv2.fillConvexPoly(mask, poly, 1)
        m = mask.astype(bool)
        grey = rng.uniform(25, 60)
        rgb[m] = np.clip(grey + rng.normal(0, 3, (int(m.sum()), 3)), 0, 255).astype(np.uint8)
        valid &= ~m
        lab2 = np.where(m, np.int8(LABEL_GRIPPER), lab2)
    depth = np.where(valid, depth, np.float32(0.0)).astype(np.float32)
    return RenderOutput(
        rgb=rgb,
        depth=depth,
        clean_depth=clean,
        label=lab2,
        light={"elevation": float(elev), "azimuth": float(azim), "intensity": float(inten), "ambient": float(amb)},
    )


def render_scene(
    phantom: Phantom | None,
    rng: np.random.Generator,
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    clutter: list[Box] | None = None,
    style: RenderStyle | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the wrist camera's RGB-D frame of the table, the phantom and optional boxes.

    Parameters
    ----------
    phantom : Phantom or None
        The breast phantom; None renders the bare table (plus ``clutter``). To show another
        object *instead of* the phantom (out-of-distribution tests), pass ``phantom=None`` and
        the object as a :class:`Box` in ``clutter``.
    rng : numpy Generator
        Draws the lighting, colours, texture and noise (same state -> same frame).
    intr : Intrinsics
        Camera intrinsics (default: the D435i colour stream, 640x480).
    extrinsics : array, shape (4, 4), optional
        base <- camera optical transform; default the camera at ``robot.HOME``.
    clutter : list of Box, optional

    Returns
    -------
    rgb : array, shape (H, W, 3), uint8
    depth : array, shape (H, W), float32 metres along the optical axis, 0 where invalid
    """
    out = render(phantom, rng, intr, extrinsics, clutter, style)
    return out.rgb, out.depth
