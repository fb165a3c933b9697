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

Pure numpy + OpenCV, vectorised; about 40-70 ms per 640x480 frame on one core.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from deepmp_edge.core.camera import D435I, Intrinsics, pixel_rays
from deepmp_edge.sim.phantom import TABLE_HEIGHT, Phantom, phantom_albedo, surface_normal

__all__ = ["Box", "RenderOutput", "RenderStyle", "render", "render_scene", "distort_pixels", "LABEL_TABLE",
           "LABEL_PHANTOM", "LABEL_BASE", "LABEL_GRIPPER"]

LABEL_NONE, LABEL_TABLE, LABEL_PHANTOM, LABEL_BASE = -1, 0, 1, 2
LABEL_GRIPPER = -2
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


def _dome_height(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dome-only height field (the plate is a box); -1 outside the dome."""
    xl, yl = ph.to_local(x, y)
    s2 = (xl / np.where(xl >= 0.0, ph.semi_a, ph.semi_back)) ** 2 + (yl / ph.semi_b) ** 2
    one = 1.0 - s2
    z = ph.base_top + ph.height * one * one + ph.nipple_height * np.exp(-(xl * xl + yl * yl) / (2 * ph.nipple_sigma**2))
    return np.where(s2 < 1.0, z, -1.0)


def _intersect_dome(ph: Phantom, o: np.ndarray, d: np.ndarray, steps: int = 16, bisect: int = 10) -> np.ndarray:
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
    near = np.linalg.norm(p0 + lam[:, None] * seg - c, axis=1) < ph.max_semi + 1e-3
    idx, dd, t_top, t_bot = idx[near], dd[near], t_top[near], t_bot[near]
    if len(idx) == 0:
        return t_hit
    # the dome in the phantom frame along each ray: (x_l, y_l) is linear in t, z too
    c, sn = np.cos(ph.yaw), np.sin(ph.yaw)
    ox, oy = o[0] - ph.x, o[1] - ph.y
    lx0, ly0 = c * ox + sn * oy, -sn * ox + c * oy
    ldx, ldy = c * dd[:, 0] + sn * dd[:, 1], -sn * dd[:, 0] + c * dd[:, 1]
    ia2, ib2, is2 = 1.0 / ph.semi_a**2, 1.0 / ph.semi_b**2, -0.5 / ph.nipple_sigma**2
    iback2 = 1.0 / ph.semi_back**2

    dz = dd[:, 2]

    def above(t: np.ndarray, ax: np.ndarray, ay: np.ndarray, az: np.ndarray) -> np.ndarray:
        """True where the ray point at t lies on or below the dome surface."""
        xl = lx0 + t * ax
        yl = ly0 + t * ay
        s2 = xl * xl * np.where(xl >= 0.0, ia2, iback2) + yl * yl * ib2
        one = 1.0 - s2
        z = ph.base_top + ph.height * one * one + ph.nipple_height * np.exp((xl * xl + yl * yl) * is2)
        return (s2 < 1.0) & (z >= o[2] + t * az)

    frac = np.linspace(0.0, 1.0, steps + 1)
    ts = t_top[:, None] + (t_bot - t_top)[:, None] * frac[None]  # [P, K+1]
    below = above(ts, ldx[:, None], ldy[:, None], dz[:, None])
    hit = below.any(axis=1)
    k = np.argmax(below, axis=1)
    rows = np.flatnonzero(hit & (k > 0))
    lo = ts[rows, k[rows] - 1]
    hi = ts[rows, k[rows]]
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        inside = above(mid, ldx[rows], ldy[rows], dz[rows])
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


@lru_cache(maxsize=8)
def _camera_rays(intr: Intrinsics, distortion: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Per-lens constants (cached): normalised ray (x, y) of every pixel (P, 2), the radius map."""
    h, w = intr.height, intr.width
    v, u = np.mgrid[0:h, 0:w]
    xd, yd = pixel_rays(u.ravel(), v.ravel(), intr)
    x, y = xd.copy(), yd.copy()
    k1, k2 = distortion
    if k1 or k2:  # invert the radial model by fixed-point iteration
        for _ in range(8):
            r2 = x * x + y * y
            f = 1.0 + k1 * r2 + k2 * r2 * r2
            x, y = xd / f, yd / f
    rr = (((u - intr.cx) / w) ** 2 + ((v - intr.cy) / w) ** 2).astype(np.float32)
    xy = np.column_stack([x, y])
    for a in (xy, rr):
        a.setflags(write=False)
    return xy, rr


@lru_cache(maxsize=8)
def _geometry(intr: Intrinsics, ext_bytes: bytes, distortion: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Per-camera constants (cached): ray directions, table hits, texture maps, vignetting."""
    ext = np.frombuffer(ext_bytes, dtype=np.float64).reshape(4, 4)
    h, w = intr.height, intr.width
    xy, rr = _camera_rays(intr, tuple(float(k) for k in distortion))
    rot, o = ext[:3, :3], ext[:3, 3].copy()
    # [P, 3] world directions with unit optical-axis component (columns: no skinny BLAS product)
    d = xy[:, 0:1] * rot[:, 0] + xy[:, 1:2] * rot[:, 1] + rot[:, 2]
    view = (-d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_tab = (TABLE_HEIGHT - o[2]) / d[:, 2]
    tab = np.isfinite(t_tab) & (t_tab > 0)
    t_tab = np.where(tab, t_tab, np.inf)
    pts = o + np.where(tab, t_tab, 0.0)[:, None] * d
    res = 256  # world-anchored texture grid over a 1.6 m square
    mapx = np.clip((pts[:, 0] + 0.8) / 1.6 * (res - 1), 0, res - 1).reshape(h, w).astype(np.float32)
    mapy = np.clip((pts[:, 1] + 0.8) / 1.6 * (res - 1), 0, res - 1).reshape(h, w).astype(np.float32)
    for a in (d, view, t_tab, tab, pts, mapx, mapy):
        a.setflags(write=False)
    return {"o": o, "d": d, "view": view, "t_tab": t_tab, "tab": tab, "table_xy": pts[:, :2].astype(np.float32),
            "mapx": mapx, "mapy": mapy, "rr": rr, "rot": rot.copy()}


def _roi(corners: np.ndarray, ext: np.ndarray, intr: Intrinsics, pad: int = 2) -> np.ndarray | None:
    # pad: pixels added around the pinhole box (more under lens distortion)
    """Flat pixel indices of the image box containing the projection of world points (K, 3)."""
    from deepmp_edge.core.camera import project, transform_points

    cam = transform_points(np.linalg.inv(ext), corners)
    if np.any(cam[:, 2] <= 1e-3):
        return np.arange(intr.width * intr.height)  # straddles the camera plane: test every ray
    uv = project(cam, intr)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + pad
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, intr.width - 1), min(v1, intr.height - 1)
    if u0 > u1 or v0 > v1:
        return None
    vv, uu = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
    return (vv * intr.width + uu).ravel()


def _bbox_corners(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    return np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])


def _table_albedo(rng: np.random.Generator, geo: dict, h: int, w: int) -> np.ndarray:
    """Full-frame table albedo (H*W, 3): random base colour, wood-like grain and blotches."""
    import cv2

    base = np.asarray(_TABLE_COLOURS[rng.integers(len(_TABLE_COLOURS))]) * rng.uniform(0.9, 1.1, 3)
    blotch = _value_noise(rng, (256, 256), (10, 10))
    b = cv2.remap(blotch, geo["mapx"], geo["mapy"], cv2.INTER_LINEAR).reshape(-1)
    grain_dir = rng.uniform(0, np.pi)
    period = rng.uniform(0.004, 0.012)
    xy = geo["table_xy"]
    along = xy[:, 0] * np.float32(np.cos(grain_dir) * 2 * np.pi / period) + xy[:, 1] * np.float32(
        np.sin(grain_dir) * 2 * np.pi / period)
    tex = 1.0 + np.float32(rng.uniform(0.03, 0.09)) * b + np.sin(along + 3.0 * b) * np.float32(rng.uniform(0.0, 0.06))
    return base.astype(np.float32)[None] * tex[:, None]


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

    from deepmp_edge.core.camera import camera_extrinsics

    ext = camera_extrinsics() if extrinsics is None else np.asarray(extrinsics, float)
    if ext.shape != (4, 4) or not np.all(np.isfinite(ext)):
        raise ValueError(f"extrinsics: expected a finite (4, 4) transform, got shape {ext.shape}")
    ext = np.ascontiguousarray(ext, dtype=np.float64)
    st = RenderStyle() if style is None else style
    dist = (float(st.distortion[0]), float(st.distortion[1]))
    geo = _geometry(intr, ext.tobytes(), dist)
    rr = _camera_rays(intr, dist)[1]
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
        idx = _roi(_bbox_corners(phantom.x - r, phantom.x + r, phantom.y - r, phantom.y + r,
                                 phantom.base_top, phantom.top), ext, intr, pad)
        if idx is not None:
            t_d = _intersect_dome(phantom, o, d[idx])
            m = t_d < t[idx]
            sel = idx[m]
            t[sel], label[sel] = t_d[m], LABEL_PHANTOM
            pts = o + t_d[m, None] * d[sel]
            normal[sel] = surface_normal(phantom, pts[:, 0], pts[:, 1])
    for k, box in enumerate(boxes):
        half = 0.5 * float(np.hypot(box.size[0], box.size[1]))
        idx = _roi(_bbox_corners(box.x - half, box.x + half, box.y - half, box.y + half,
                                 box.z0, box.z0 + box.size[2]), ext, intr, pad)
        if idx is None:
            continue
        t_b, n_b = _intersect_box(box, o, d[idx])
        m = t_b < t[idx]
        sel = idx[m]
        t[sel], normal[sel] = t_b[m], n_b[m]
        label[sel] = LABEL_BASE if k < n_plate else 3 + k - n_plate
    hit = np.isfinite(t)
    t[~hit] = 0.0
    obj = np.flatnonzero(label > LABEL_TABLE)  # pixels showing anything but the table
    pts_obj = o + t[obj, None] * d[obj]

    # albedo
    albedo = _table_albedo(rng, geo, h, w)
    albedo[~hit] = 0.0
    skin_gain = rng.uniform(0.9, 1.08) * rng.uniform(0.96, 1.04, 3)
    lab_obj = label[obj]
    if phantom is not None:
        mp = lab_obj == LABEL_PHANTOM
        albedo[obj[mp]] = phantom_albedo(phantom, pts_obj[mp, 0], pts_obj[mp, 1]) * skin_gain
        if st.skin_texture > 0 and mp.any():
            mottle = _value_noise(rng, (h, w), (30, 40)) + 0.5 * _value_noise(rng, (h, w), (120, 160))
            albedo[obj[mp]] *= (1.0 + np.float32(st.skin_texture) * mottle.reshape(-1)[obj[mp]])[:, None]
    for k, box in enumerate(boxes):
        mb = lab_obj == (LABEL_BASE if k < n_plate else 3 + k - n_plate)
        albedo[obj[mb]] = np.asarray(box.colour) * (skin_gain if k < n_plate else 1.0)
    speckle = _value_noise(rng, (h, w), (60, 80)).reshape(-1)
    albedo *= (1.0 + 0.02 * speckle)[:, None]

    # light: direction, intensity, ambient; cast shadow of the dome on what lies below it
    elev, azim = rng.uniform(np.radians(45), np.radians(80)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    inten, amb = rng.uniform(0.7, 1.0), rng.uniform(0.22, 0.38)
    lam = np.clip(normal @ light.astype(np.float32), 0.0, None)
    shade = np.ones(h * w, dtype=np.float32)
    if phantom is not None:
        reach = phantom.footprint_radius + phantom.top / np.tan(elev) + 0.01
        idx = _roi(_bbox_corners(phantom.x - reach, phantom.x + reach, phantom.y - reach, phantom.y + reach,
                                 TABLE_HEIGHT, phantom.base_top), ext, intr, pad)
        if idx is not None:
            cand = idx[hit[idx] & (label[idx] != LABEL_PHANTOM)]
            p = o + t[cand, None] * d[cand]
            occl = np.zeros(len(cand), bool)
            for s in np.linspace(0.004, phantom.top / np.sin(elev), 14):
                q = p + s * light
                occl |= _dome_height(phantom, q[:, 0], q[:, 1]) > q[:, 2]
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

    # depth: z^2 noise, a smooth low-frequency wobble, quantisation, holes
    clean = t.reshape(h, w)
    z = clean.astype(np.float32)
    wobble = np.float32(0.3e-3) * _value_noise(rng, (h, w), (6, 8))
    depth = z + np.float32(DEPTH_NOISE) * z * z * rng.standard_normal((h, w), dtype=np.float32) + wobble
    if st.silicone_bias:
        depth = np.where(label.reshape(h, w) == LABEL_PHANTOM, depth + np.float32(st.silicone_bias), depth)
    depth = np.rint(depth / np.float32(DEPTH_UNIT)) * np.float32(DEPTH_UNIT)
    valid = hit.reshape(h, w) & (z > 0.11)  # D435i minimum range
    gy, gx = np.gradient(z)
    jump = (np.abs(gx) + np.abs(gy)) > 0.005
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    r1 = rng.random((h, w), dtype=np.float32)
    r2 = rng.random((h, w), dtype=np.float32)
    if st.flying_pixels > 0:  # edge pixels mixing the near and far side instead of a hole
        near = cv2.erode(z, np.ones((3, 3), np.uint8))
        far = cv2.dilate(z, np.ones((3, 3), np.uint8))
        mix = rng.random((h, w), dtype=np.float32)
        flying = jump & (r1 < 0.8) & (r2 < np.float32(st.flying_pixels))
        depth = np.where(flying, near + (far - near) * mix, depth)
        valid &= ~(jump & (r1 < 0.8) & ~flying)
    else:
        valid &= ~(jump & (r1 < 0.8))
    if st.shadow_band:  # background left of a foreground edge, unseen by the second imager
        disp = np.where(z > 0, np.float32(intr.fx * st.baseline) / np.maximum(z, 1e-3), 0).astype(np.float32)
        occl = np.zeros((h, w), bool)
        k_max = int(min(48, np.ceil(float(disp.max() - disp[disp > 0].min())) if (disp > 0).any() else 0))
        for k in range(1, k_max + 1):
            occl[:, :-k] |= (disp[:, k:] - disp[:, :-k]) > k
        valid &= ~occl
    if len(obj):
        grazing = np.ones(h * w, dtype=np.float32)
        grazing[obj] = np.einsum("pi,pi->p", normal[obj], geo["view"][obj])
        valid &= ~((grazing.reshape(h, w) < 0.35) & (r2 < 0.7))
    lum = (albedo.mean(axis=1) * diffuse).reshape(h, w)
    valid &= ~((lum < 0.06) & (r1 > 0.4))
    valid &= r2 > rng.uniform(0.002, 0.008) * st.hole_scale
    blobs = _value_noise(rng, (h, w), (24, 32))
    valid &= blobs < rng.uniform(2.3, 2.9) / max(st.hole_scale, 1e-6) ** 0.25
    lab2 = label.reshape(h, w)
    if st.gripper:  # the two finger tips rising from the bottom edge: dark, closer than the min range
        import cv2 as _cv2

        mask = np.zeros((h, w), np.uint8)
        tip_h = int(rng.uniform(0.10, 0.18) * h)
        half = int(rng.uniform(0.035, 0.05) * w)
        for cu in (rng.uniform(0.28, 0.34) * w, rng.uniform(0.66, 0.72) * w):
            cu = int(cu)
            poly = np.array([[cu - half, h], [cu + half, h], [cu + int(0.7 * half), h - tip_h],
                             [cu - int(0.7 * half), h - tip_h]], np.int32)
            _cv2.fillConvexPoly(mask, poly, 1)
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
