"""CPU ray-caster of the palpation scene as the wrist RealSense D435i sees it.

Every pixel's ray (through :mod:`deepmp_edge.camera`'s pinhole model, so the renderer and the
runtime share one camera) is intersected with the table plane, the phantom's analytic height
field (ray marching then bisection) and any boxes (slab test); the nearest hit wins. Colour is
Lambertian with a randomised directional light, ambient term, a cast shadow of the phantom, a
weak specular sheen on the silicone, a procedural table texture, and camera effects (exposure,
white balance, vignetting, blur, sensor noise). Depth is the optical-axis distance with
D435i-like noise (standard deviation growing with z^2, 1 mm quantisation) and holes (steep or
discontinuous surfaces, dark surfaces, random speckle and blobs), 0 where invalid.

Pure numpy + OpenCV, vectorised; about 40-70 ms per 640x480 frame on one core.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import D435I, Intrinsics
from .scene import TABLE_HEIGHT, Phantom, phantom_albedo, surface_normal

__all__ = ["Box", "RenderOutput", "render", "render_scene", "LABEL_TABLE", "LABEL_PHANTOM", "LABEL_BASE"]

LABEL_NONE, LABEL_TABLE, LABEL_PHANTOM, LABEL_BASE = -1, 0, 1, 2
#: Depth noise standard deviation = DEPTH_NOISE * z^2 (metres; 0.9 mm at 0.55 m).
DEPTH_NOISE = 0.003
#: Depth quantisation step (the D435i's default depth unit), metres.
DEPTH_UNIT = 0.001
_TABLE_COLOURS = (
    (0.62, 0.46, 0.30),  # light wood
    (0.50, 0.36, 0.24),  # darker wood
    (0.55, 0.56, 0.58),  # grey laminate
    (0.70, 0.70, 0.68),  # white laminate
    (0.36, 0.40, 0.45),  # blue-grey mat
)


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


def _dome_height(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dome-only height field (the plate is a box); -1 outside the dome."""
    xl, yl = ph.to_local(x, y)
    s2 = (xl / ph.semi_a) ** 2 + (yl / ph.semi_b) ** 2
    one = 1.0 - s2
    z = ph.base_top + ph.height * one * one + ph.nipple_height * np.exp(-(xl * xl + yl * yl) / (2 * ph.nipple_sigma**2))
    return np.where(s2 < 1.0, z, -1.0)


def _intersect_dome(ph: Phantom, o: np.ndarray, d: np.ndarray, steps: int = 40, bisect: int = 10) -> np.ndarray:
    """Ray parameter of the first dome hit for rays o + t d (d: (P, 3)); inf where missed."""
    t_hit = np.full(len(d), np.inf)
    dz = d[:, 2]
    ok = dz < -1e-9
    if not ok.any():
        return t_hit
    idx = np.flatnonzero(ok)
    dd = d[idx]
    t_top = (ph.top + 1e-4 - o[2]) / dd[:, 2]
    t_bot = (ph.base_top - o[2]) / dd[:, 2]
    # keep rays whose segment between the two heights passes within the footprint circle
    p0 = o[:2] + t_top[:, None] * dd[:, :2]
    p1 = o[:2] + t_bot[:, None] * dd[:, :2]
    c = np.array([ph.x, ph.y])
    seg = p1 - p0
    lam = np.clip(np.einsum("pi,pi->p", c - p0, seg) / np.maximum(np.einsum("pi,pi->p", seg, seg), 1e-18), 0, 1)
    near = np.linalg.norm(p0 + lam[:, None] * seg - c, axis=1) < max(ph.semi_a, ph.semi_b) + 1e-3
    idx, dd, t_top, t_bot = idx[near], dd[near], t_top[near], t_bot[near]
    if len(idx) == 0:
        return t_hit
    frac = np.linspace(0.0, 1.0, steps + 1)
    ts = t_top[:, None] + (t_bot - t_top)[:, None] * frac[None]  # [P, K+1]
    px = o[0] + ts * dd[:, 0:1]
    py = o[1] + ts * dd[:, 1:2]
    pz = o[2] + ts * dd[:, 2:3]
    below = _dome_height(ph, px, py) >= pz  # [P, K+1]
    hit = below.any(axis=1)
    k = np.argmax(below, axis=1)
    rows = np.flatnonzero(hit & (k > 0))
    lo = ts[rows, k[rows] - 1]
    hi = ts[rows, k[rows]]
    dr = dd[rows]
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        q = o + mid[:, None] * dr
        inside = _dome_height(ph, q[:, 0], q[:, 1]) >= q[:, 2]
        hi = np.where(inside, mid, hi)
        lo = np.where(inside, lo, mid)
    t_hit[idx[rows]] = hi
    return t_hit


def _intersect_box(box: Box, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: ray parameter (P,) of the entry hit (inf if missed) and its world normal (P, 3)."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    ol = np.array([c * (o[0] - box.x) + s * (o[1] - box.y), -s * (o[0] - box.x) + c * (o[1] - box.y), o[2] - box.z0])
    dl = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    lo = np.array([-box.size[0] / 2, -box.size[1] / 2, 0.0])
    hi = np.array([box.size[0] / 2, box.size[1] / 2, box.size[2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (lo - ol) * inv
        t2 = (hi - ol) * inv
    tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    tmax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
    t_near = tmin.max(axis=1)
    t_far = tmax.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    axis = np.argmax(tmin, axis=1)
    nl = np.zeros((len(d), 3))
    nl[np.arange(len(d)), axis] = -np.sign(dl[np.arange(len(d)), axis])
    nw = np.column_stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]])
    return np.where(hit, t_near, np.inf), nw


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Smooth noise in about [-1, 1] of ``shape`` from a random grid of ``cells`` (bicubic)."""
    import cv2

    grid = rng.standard_normal(cells).astype(np.float32)
    return cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _table_texture(rng: np.random.Generator, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table albedo (P, 3) at world points: a random base colour with wood-like grain and blotches."""
    import cv2

    base = np.asarray(_TABLE_COLOURS[rng.integers(len(_TABLE_COLOURS))]) * rng.uniform(0.9, 1.1, 3)
    # world-anchored textures on a 1.6 m square sampled with bilinear remapping
    res = 256
    blotch = _value_noise(rng, (res, res), (10, 10))
    grain_dir = rng.uniform(0, np.pi)
    period = rng.uniform(0.004, 0.012)
    gx = ((x + 0.8) / 1.6 * (res - 1)).astype(np.float32)
    gy = ((y + 0.8) / 1.6 * (res - 1)).astype(np.float32)
    b = cv2.remap(blotch, gx.reshape(-1, 1), gy.reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    b = b.reshape(-1)
    along = x * np.cos(grain_dir) + y * np.sin(grain_dir)
    grain = np.sin(2 * np.pi * along / period + 3.0 * b) * rng.uniform(0.0, 0.06)
    tex = 1.0 + rng.uniform(0.03, 0.09) * b + grain
    return base[None] * tex[:, None], base


def render(
    phantom: Phantom | None,
    rng: np.random.Generator,
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    clutter: list[Box] | None = None,
) -> RenderOutput:
    """Render one RGB-D frame of the scene (see :func:`render_scene`) with its ground truth."""
    import cv2

    from ..camera import camera_extrinsics

    ext = camera_extrinsics() if extrinsics is None else np.asarray(extrinsics, float)
    if ext.shape != (4, 4) or not np.all(np.isfinite(ext)):
        raise ValueError(f"extrinsics: expected a finite (4, 4) transform, got shape {ext.shape}")
    h, w = intr.height, intr.width
    boxes = list(clutter or [])
    if phantom is not None and phantom.base_half is not None:
        boxes.insert(0, Box(phantom.x, phantom.y, phantom.yaw,
                            (2 * phantom.base_half, 2 * phantom.base_half, phantom.base_thickness),
                            tuple(np.asarray(phantom.skin) * 0.97), TABLE_HEIGHT))
    n_plate = 1 if (phantom is not None and phantom.base_half is not None) else 0

    # rays: camera-frame direction (x_n, y_n, 1) so that the ray parameter is the depth z
    v, u = np.mgrid[0:h, 0:w]
    dc = np.stack([(u.ravel() - intr.cx) / intr.fx, (v.ravel() - intr.cy) / intr.fy, np.ones(h * w)], 1)
    rot, o = ext[:3, :3], ext[:3, 3]
    d = dc @ rot.T  # [P, 3] world directions
    view = -d / np.linalg.norm(d, axis=1, keepdims=True)

    t = np.full(h * w, np.inf)
    label = np.full(h * w, LABEL_NONE, dtype=np.int8)
    normal = np.zeros((h * w, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_tab = (TABLE_HEIGHT - o[2]) / d[:, 2]
    tab = np.isfinite(t_tab) & (t_tab > 0)
    t[tab], label[tab], normal[tab] = t_tab[tab], LABEL_TABLE, (0.0, 0.0, 1.0)
    if phantom is not None:
        t_d = _intersect_dome(phantom, o, d)
        m = t_d < t
        t[m], label[m] = t_d[m], LABEL_PHANTOM
        pts = o + t_d[m, None] * d[m]
        normal[m] = surface_normal(phantom, pts[:, 0], pts[:, 1])
    for k, box in enumerate(boxes):
        t_b, n_b = _intersect_box(box, o, d)
        m = t_b < t
        t[m], normal[m] = t_b[m], n_b[m]
        label[m] = LABEL_BASE if k < n_plate else 3 + k - n_plate
    hit = np.isfinite(t)
    t[~hit] = 0.0
    pts = o + t[:, None] * d

    # albedo
    albedo = np.zeros((h * w, 3))
    mt = label == LABEL_TABLE
    albedo[mt], table_base = _table_texture(rng, pts[mt, 0], pts[mt, 1])
    skin_gain = rng.uniform(0.9, 1.08) * rng.uniform(0.96, 1.04, 3)
    if phantom is not None:
        mp = label == LABEL_PHANTOM
        albedo[mp] = phantom_albedo(phantom, pts[mp, 0], pts[mp, 1]) * skin_gain
    for k, box in enumerate(boxes):
        mb = label == (LABEL_BASE if k < n_plate else 3 + k - n_plate)
        albedo[mb] = np.asarray(box.colour) * (skin_gain if k < n_plate else 1.0)
    speckle = _value_noise(rng, (h, w), (60, 80)).reshape(-1)
    albedo *= (1.0 + 0.02 * speckle)[:, None]

    # light: direction, intensity, ambient; cast shadow of the dome on what lies below it
    elev, azim = rng.uniform(np.radians(45), np.radians(80)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    inten, amb = rng.uniform(0.7, 1.0), rng.uniform(0.22, 0.38)
    lam = np.clip(normal @ light, 0.0, None)
    shadow = np.ones(h * w)
    if phantom is not None:
        cand = np.flatnonzero(hit & (label != LABEL_PHANTOM) & (
            np.hypot(pts[:, 0] - phantom.x, pts[:, 1] - phantom.y)
            < phantom.footprint_radius + phantom.top / np.tan(elev) + 0.01))
        if len(cand):
            occl = np.zeros(len(cand), bool)
            for s in np.linspace(0.004, phantom.top / np.sin(elev), 14):
                q = pts[cand] + s * light
                occl |= _dome_height(phantom, q[:, 0], q[:, 1]) > q[:, 2]
            shadow[cand[occl]] = 0.0
        shadow = cv2.GaussianBlur(shadow.reshape(h, w).astype(np.float32), (0, 0), 2.0).reshape(-1)
    half = light[None] + view
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    spec = np.where(label == LABEL_PHANTOM, np.clip(np.einsum("pi,pi->p", normal, half), 0, 1) ** 40, 0.0)
    radiance = albedo * (amb + inten * lam * shadow)[:, None] + (rng.uniform(0.02, 0.08) * inten * shadow * spec)[:, None]

    # camera: exposure, white balance, vignetting, optics blur, sensor noise, gamma
    img = radiance.reshape(h, w, 3) * rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3)
    rr = ((u - intr.cx) / intr.width) ** 2 + ((v - intr.cy) / intr.width) ** 2
    img *= (1.0 - rng.uniform(0.1, 0.3) * rr)[..., None]
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.5, 0.9))
    img = np.clip(img, 0.0, 1.0) ** (1 / 2.2) * 255.0
    img += rng.normal(0.0, rng.uniform(1.5, 3.5), img.shape) + rng.normal(0, 0.02, img.shape) * img
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # depth: z^2 noise, a smooth low-frequency wobble, quantisation, holes
    clean = t.reshape(h, w)
    z = clean
    wobble = 0.3e-3 * _value_noise(rng, (h, w), (6, 8))
    depth = z + DEPTH_NOISE * z**2 * rng.standard_normal((h, w)) + wobble
    depth = np.rint(depth / DEPTH_UNIT) * DEPTH_UNIT
    valid = hit.reshape(h, w) & (z > 0.11)  # D435i minimum range
    gy, gx = np.gradient(clean)
    jump = np.hypot(gx, gy) > 0.004
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    valid &= ~(jump & (rng.random((h, w)) < 0.8))
    grazing = np.einsum("pi,pi->p", normal, view).reshape(h, w)
    valid &= ~((grazing < 0.35) & (rng.random((h, w)) < 0.7))
    lum = albedo.mean(axis=1).reshape(h, w) * (amb + inten * lam * shadow).reshape(h, w)
    valid &= ~((lum < 0.06) & (rng.random((h, w)) < 0.6))
    valid &= rng.random((h, w)) > rng.uniform(0.002, 0.008)
    blobs = _value_noise(rng, (h, w), (24, 32))
    valid &= blobs < np.quantile(blobs, 1.0 - rng.uniform(0.002, 0.01))
    depth = np.where(valid, depth, 0.0).astype(np.float32)
    return RenderOutput(
        rgb=rgb,
        depth=depth,
        clean_depth=clean,
        label=label.reshape(h, w),
        light={"elevation": float(elev), "azimuth": float(azim), "intensity": float(inten), "ambient": float(amb)},
    )


def render_scene(
    phantom: Phantom | None,
    rng: np.random.Generator,
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    clutter: list[Box] | None = None,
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
    out = render(phantom, rng, intr, extrinsics, clutter)
    return out.rgb, out.depth
