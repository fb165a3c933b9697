"""The renderer's geometry: every pixel's ray and what it hits first.

Rays come through :mod:`deepmp_edge.core.camera`'s pinhole model (plus an optional radial lens
distortion, inverted by fixed-point iteration) and are cached per camera
(:func:`camera_rays`, :func:`camera_geometry`: directions, table hits, texture coordinates).
The phantom's dome is its analytic height field, intersected by ray marching then bisection
(:func:`intersect_dome`); boxes (the base plate, distractors) by the slab test
(:func:`intersect_box`). :func:`pixel_box` limits both to the pixels whose rays can hit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from deepmp_edge.core.camera import Intrinsics, pixel_rays, project, transform_points
from deepmp_edge.sim.phantom import TABLE_HEIGHT, Phantom

__all__ = ["bbox_corners", "camera_geometry", "camera_rays", "dome_height_field", "intersect_box", "intersect_dome",
           "pixel_box"]


def dome_height_field(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dome-only height field (the plate is a box); -1 outside the dome."""
    xl, yl = ph.to_local(x, y)
    s2 = (xl / np.where(xl >= 0.0, ph.semi_a, ph.semi_back)) ** 2 + (yl / ph.semi_b) ** 2
    one = 1.0 - s2
    z = ph.base_top + ph.height * one * one + ph.nipple_height * np.exp(-(xl * xl + yl * yl) / (2 * ph.nipple_sigma**2))
    return np.where(s2 < 1.0, z, -1.0)


def intersect_dome(ph: Phantom, o: np.ndarray, d: np.ndarray, steps: int = 16, bisect: int = 10) -> np.ndarray:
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


def intersect_box(box, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of a :class:`~deepmp_edge.sim.render.Box` (x, y, yaw, size, z0): ray parameter (P,)
    of the entry hit (inf if missed) and its world normal (P, 3)."""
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


@lru_cache(maxsize=8)
def camera_rays(intr: Intrinsics, distortion: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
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
def camera_geometry(intr: Intrinsics, ext_bytes: bytes, distortion: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Per-camera constants (cached): ray directions, table hits, texture maps, vignetting."""
    ext = np.frombuffer(ext_bytes, dtype=np.float64).reshape(4, 4)
    h, w = intr.height, intr.width
    xy, rr = camera_rays(intr, tuple(float(k) for k in distortion))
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


def pixel_box(corners: np.ndarray, ext: np.ndarray, intr: Intrinsics, pad: int = 2) -> np.ndarray | None:
    """Flat pixel indices of the image box containing the projection of world points (K, 3),
    grown by ``pad`` pixels (more under lens distortion); None when it misses the image."""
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


def bbox_corners(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    return np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
