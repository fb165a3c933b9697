"""The workspace the robot must respect: the table plane and the phantom's surface (base frame).

A :class:`Scene` holds the table height and the phantom as a triangle mesh (vertices in metres in
the robot base frame, faces as vertex indices). The phantom seen by a camera above it is a 2.5-D
surface, so the scene also rasterises the mesh into a regular height field (top surface, 3 mm
cells) used for the contact rules: the *depth* of a point is the surface height above it minus
its height (positive = inside the phantom), measured vertically, which over-estimates the depth
along the normal on sloped skin (conservative for the indentation limit).

:func:`scene_from_depth` builds a scene from a depth image: a RANSAC plane fit for the table and
a triangulated, downsampled pixel grid for everything standing on it; its numbers (including the
table's tilt bound, which refuses a frame) are a frozen :class:`SceneConfig`, recorded in every
plan with the planner's config.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from deepmp_edge.core.camera import Intrinsics, depth_to_points, pixel_rays, transform_points
from deepmp_edge.core.geometry import rotation_between
from deepmp_edge.core.order_stats import median
from deepmp_edge.core.raster import fill_holes  # the depth's hole filling (re-exported: callers import it here)
from deepmp_edge.core.validate import as_array
from deepmp_edge.core.errors import InputError

__all__ = ["Scene", "SceneConfig", "scene_from_depth", "SceneError", "CameraCorrection", "level_camera", "raster_heights"]

#: Height-field cell size, metres.
RASTER_RES = 0.003


class SceneError(InputError):
    """The depth image does not show a usable table (and phantom)."""


@dataclass(frozen=True)
class SceneConfig:
    """How :func:`scene_from_depth` builds a scene (SI units: metres, degrees).

    Attributes
    ----------
    stride : int
        Pixel stride of the triangulated grid (6 gives a few thousand triangles on a phantom).
    min_height : float
        m. Points this far above the fitted table belong to the phantom (or anything on it).
    max_edge : float
        m. Triangles with a longer edge (depth discontinuities) are dropped.
    max_tilt_deg : float
        The fitted table normal must be within this angle of the base z axis (else refused).
    seed : int
        Seed of the RANSAC table fit (the same frame gives the same scene).
    level : bool
        Correct the camera pose against the table first (:func:`level_camera`), as the planner
        does, so a checker rebuilding the scene from the same depth gets the planner's scene.
    """

    stride: int = 6
    min_height: float = 0.004
    max_edge: float = 0.03
    max_tilt_deg: float = 10.0
    seed: int = 0
    level: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class Scene:
    """Table plane z = ``table_height`` and the phantom mesh, base frame, metres.

    Parameters
    ----------
    table_height : float
        Height of the table plane in the base frame (0 when the robot stands on it).
    phantom_vertices : array, shape (V, 3)
    phantom_faces : array of int, shape (F, 3)
        May be empty (V = F = 0) for a scene with the table only.
    source : str
        Where the scene came from (recorded in reports).
    """

    table_height: float
    phantom_vertices: np.ndarray
    phantom_faces: np.ndarray
    source: str = "mesh"
    _raster: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        th = float(self.table_height)
        if not np.isfinite(th):
            raise ValueError(f"table_height: expected a finite number, got {self.table_height}")
        v = as_array("phantom_vertices", np.asarray(self.phantom_vertices, dtype=float).reshape(-1, 3), shape=(None, 3))
        f = np.asarray(self.phantom_faces).reshape(-1, 3)
        if f.dtype.kind not in "iu":
            raise ValueError(f"phantom_faces: expected integer vertex indices, got dtype {f.dtype}")
        f = f.astype(np.int64)
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"phantom_faces: indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "table_height", th)
        object.__setattr__(self, "phantom_vertices", v)
        object.__setattr__(self, "phantom_faces", f)
        object.__setattr__(self, "_raster", _rasterise(v, f, th))

    @property
    def has_phantom(self) -> bool:
        return len(self.phantom_faces) > 0

    @property
    def phantom_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo (3,), hi (3,)) of the phantom; an empty box without one
        (read-only arrays, computed on first use and kept: stages 3 and 6 ask per geometry)."""
        bounds = self.__dict__.get("_phantom_bounds")
        if bounds is None:
            if self.has_phantom:
                lo, hi = self.phantom_vertices.min(axis=0), self.phantom_vertices.max(axis=0)
            else:
                lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
            lo.setflags(write=False)
            hi.setflags(write=False)
            bounds = (lo, hi)
            object.__setattr__(self, "_phantom_bounds", bounds)
        return bounds

    def surface_height(self, xy: np.ndarray) -> np.ndarray:
        """Height of the top surface (phantom or table) above points, shape (P,) for xy (P, 2)."""
        return raster_heights(self, *np.asarray(xy, dtype=float).reshape(-1, 2).T)[0]

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Vertical depth below the phantom surface, shape (P,) for points (P, 3); > 0 inside."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return self.surface_height(p[:, :2]) - p[:, 2]

    def any_inside(self, points: np.ndarray) -> np.ndarray:
        """Whether any point of each set lies below the surface (:meth:`depth` > 0), shape (M,)
        for point sets (M, N, 3). Only points lower than the highest raster height can be below
        the surface (a bilinear interpolation never exceeds its corners): the rest are not
        looked up."""
        p = np.asarray(points, dtype=float)
        m = len(p)
        p = p.reshape(m, -1, 3)
        top = self.__dict__.get("_top")
        if top is None:
            heights = self._raster[1]
            top = float(max(heights.max(), self.table_height)) if heights.size else self.table_height
            object.__setattr__(self, "_top", top)
        flat = p.reshape(-1, 3)
        low = np.flatnonzero(flat[:, 2] < top)
        out = np.zeros(m, dtype=bool)
        if len(low):
            out[low[self.depth(flat[low]) > 0] // p.shape[1]] = True
        return out

    def normal_depth(self, points: np.ndarray, step: float = 2 * RASTER_RES) -> np.ndarray:
        """Depth below the surface measured along its normal, shape (P,); > 0 inside.

        The vertical depth times the cosine of the local slope, cos = 1 / sqrt(1 + |grad h|^2),
        with the gradient of :meth:`surface_height` by central differences over ``step``: the
        distance to the tangent plane, which is what a finger pressing along the normal feels.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        xy = p[:, :2]
        ex, ey = np.array([step, 0.0]), np.array([0.0, step])
        gx = (self.surface_height(xy + ex) - self.surface_height(xy - ex)) / (2 * step)
        gy = (self.surface_height(xy + ey) - self.surface_height(xy - ey)) / (2 * step)
        return self.depth(p) / np.sqrt(1.0 + gx**2 + gy**2)

    def to_dict(self) -> dict:
        return {"source": self.source, "table_height": self.table_height,
                "phantom_vertices": len(self.phantom_vertices), "phantom_faces": len(self.phantom_faces)}


def raster_heights(scene: Scene, x: np.ndarray, y: np.ndarray) -> tuple:
    """:meth:`Scene.surface_height` at x (P,), y (P,), and the int64 floor indices ix, iy (P,) of
    each point's cell (None for an empty raster; the contact rules read their slope cells there).
    Bilinear, the table off the raster: one gather per corner from a shifted view of the flat
    raster, the same products and sums in the same order as 2-D indexing. Returns (heights, ix, iy)."""
    origin, heights = scene._raster
    if heights.size == 0:
        return np.full(len(x), scene.table_height), None, None
    nx, ny = heights.shape
    gx, gy = (x - origin[0]) / RASTER_RES, (y - origin[1]) / RASTER_RES
    fx, fy = np.floor(gx), np.floor(gy)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    fx, fy = gx - fx, gy - fy
    ok = (ix >= 0) & (iy >= 0) & (ix < nx - 1) & (iy < ny - 1)
    flat = np.where(ok, ix * ny + iy, 0)
    h0 = heights.reshape(-1)
    h1, h2, h3, ax, ay = h0[ny:], h0[1:], h0[ny + 1:], 1 - fx, 1 - fy  # corners (i+1, j), (i, j+1), (i+1, j+1)
    val = h0.take(flat) * ax * ay + h1.take(flat) * fx * ay + h2.take(flat) * ax * fy + h3.take(flat) * fx * fy
    return np.where(ok, val, scene.table_height), ix, iy


def _rasterise(v: np.ndarray, f: np.ndarray, table: float) -> tuple[np.ndarray, np.ndarray]:
    """Top-surface height field of a mesh: (origin (2,), heights (nx, ny)), table where empty."""
    if len(f) == 0:
        return np.zeros(2), np.zeros((0, 0))
    lo = v[:, :2].min(axis=0) - 2 * RASTER_RES
    hi = v[:, :2].max(axis=0) + 2 * RASTER_RES
    n = np.ceil((hi - lo) / RASTER_RES).astype(np.int64) + 1
    heights = np.full(int(n[0] * n[1]), table)
    tri = v[f]  # [F, 3 corners, 3]
    tmin = np.ceil((tri[:, :, :2].min(axis=1) - lo) / RASTER_RES).astype(np.int64)
    tmax = np.floor((tri[:, :, :2].max(axis=1) - lo) / RASTER_RES).astype(np.int64)
    cnt = np.clip(tmax - tmin + 1, 0, None)  # [F, 2]
    per = cnt[:, 0] * cnt[:, 1]
    keep = per > 0
    if not keep.any():
        return lo, heights.reshape(n[0], n[1])
    tid = np.repeat(np.flatnonzero(keep), per[keep])
    # index of each candidate grid point inside its triangle's bounding box
    start = np.repeat(np.cumsum(per[keep]) - per[keep], per[keep])
    k = np.arange(len(tid)) - start
    gx = tmin[tid, 0] + k // cnt[tid, 1]
    gy = tmin[tid, 1] + k % cnt[tid, 1]
    px, py = lo[0] + gx * RASTER_RES, lo[1] + gy * RASTER_RES
    a, b, c = tri[tid, 0], tri[tid, 1], tri[tid, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    good = np.abs(det) > 1e-14
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / det
        l2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    l0 = 1 - l1 - l2
    eps = -1e-9
    inside = good & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    z = l0 * a[:, 2] + l1 * b[:, 2] + l2 * c[:, 2]
    flat = gx * n[1] + gy
    np.maximum.at(heights, flat[inside], z[inside])
    covered = np.zeros(len(heights), dtype=bool)
    covered[flat[inside]] = True
    return lo, _bridge_holes(heights.reshape(n[0], n[1]), covered.reshape(n[0], n[1]))


#: Gaps in a depth mesh up to this many raster cells across are skin the camera did not resolve.
BRIDGE_CELLS = 1


def _bridge_holes(heights: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """The height field (nx, ny) with small uncovered gaps inside the mesh's footprint filled by
    the mean of the covered cells around them.

    A depth mesh loses triangles on a steep flank seen at a grazing angle (the edge-length rule
    that drops depth discontinuities) and where the D435i's holes are wider than
    :func:`fill_holes` bridges: a 6 mm patch of "table" in the middle of the slope, into which
    a wedge's contact would dive and at which its end was read (25 mm short on a training-domain
    frame). A gap that a closing with a (2 ``BRIDGE_CELLS`` + 1)-cell square closes is skin:
    bridging it raises the surface there, which only makes the clearance checks stricter. The
    outer boundary of the footprint is kept (a closing does not grow a convex outline).
    """
    import cv2

    if heights.size == 0 or covered.all() or not covered.any():
        return heights
    k = np.ones((2 * BRIDGE_CELLS + 1, 2 * BRIDGE_CELLS + 1), np.uint8)
    closed = cv2.morphologyEx(covered.astype(np.uint8), cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0).astype(bool)
    gap = closed & ~covered
    if not gap.any():
        return heights
    w = covered.astype(np.float64)
    num = cv2.boxFilter(np.where(covered, heights, 0.0), -1, k.shape, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(w, -1, k.shape, normalize=False, borderType=cv2.BORDER_CONSTANT)
    out = heights.copy()
    fill = gap & (den > 0)
    out[fill] = np.maximum(out[fill], num[fill] / den[fill])
    return out


def _ransac_plane(p: np.ndarray, rng: np.random.Generator, iters: int = 200, tol: float = 0.004):
    """Plane (unit normal n with n_z > 0, offset d: n.x = d) with the most inliers within ``tol``."""
    idx = rng.integers(0, len(p), size=(iters, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-9
    n = n[ok] / nn[ok, None]
    n *= np.sign(n[:, 2:3] + 1e-12)
    d = np.einsum("ij,ij->i", n, a[ok])
    sub = p[rng.integers(0, len(p), size=min(len(p), 2000))]
    # each candidate's inliers among the sample, counted on blocks of 250 points (a block's
    # distances stay in cache, and are formed in place): the counts of the whole sample at once
    nt = np.ascontiguousarray(n.T)
    score = np.zeros(len(n), dtype=np.intp)
    for i in range(0, len(sub), 250):
        dist = sub[i:i + 250] @ nt
        dist -= d
        np.abs(dist, out=dist)
        score += (dist < tol).sum(axis=0)
    best = int(np.argmax(score))
    nb, db = n[best], d[best]
    inl = np.abs(p @ nb - db) < tol
    # least-squares refit on the inliers
    nb, centre = _plane_fit(*p[inl].T)
    return nb, float(nb @ centre), inl


def _plane_fit(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares plane of points given as coordinate columns x, y, z (each (P,)): its
    unit normal (3,) with n_z >= 0 and the points' centroid (3,).

    The normal is the eigenvector of the centred points' 3 x 3 scatter matrix with the smallest
    eigenvalue, which is the last right singular vector of the centred points (what an SVD of the
    (P, 3) matrix gives, at a fraction of its cost): its rounding error is about eps times the
    ratio of the largest to the second eigenvalue (O(1) for a table seen from above), within
    1e-14 of the SVD's on the perception-parity frames."""
    c = np.array([x.mean(), y.mean(), z.mean()])
    dx, dy, dz = x - c[0], y - c[1], z - c[2]
    xy, xz, yz = dx @ dy, dx @ dz, dy @ dz
    m = np.array([[dx @ dx, xy, xz], [xy, dy @ dy, yz], [xz, yz, dz @ dz]])
    n = np.linalg.eigh(m)[1][:, 0]
    return n * np.sign(n[2] + 1e-12), c


@dataclass(frozen=True)
class CameraCorrection:
    """The camera pose corrected against the table it sees.

    The robot stands on the table, so the table is the base frame's plane z = ``table_height``;
    the wrist camera's pose at the home posture carries its calibration error and the arm's
    repeatability (training domain: 0.2 deg per axis and 1 mm sd, 2-5 mm at the phantom). The
    table seen through the calibrated pose is then tilted and offset: the rotation about the
    camera's centre that levels it, and the vertical shift that puts it at ``table_height``,
    remove the tilt part of the error (the part that moves points sideways most: 0.5 deg is 4.8
    mm at 0.55 m). A turn about the vertical and a sideways shift of the camera cannot be seen in
    a plane and stay.

    Attributes
    ----------
    extrinsics : array (4, 4), the corrected camera pose in the base frame
    tilt : float, rad, the rotation applied
    offset : float, m, the vertical shift applied
    inliers : int, table points the plane was fitted to
    """

    extrinsics: np.ndarray
    tilt: float
    offset: float
    inliers: int

    def to_dict(self) -> dict:
        return {"tilt_deg": float(np.degrees(self.tilt)), "offset_mm": 1000 * float(self.offset),
                "inliers": int(self.inliers)}


def level_camera(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, table_height: float = 0.0,
                     band: float = 0.02, tol: float = 0.003, iters: int = 4, stride: int = 4) -> CameraCorrection:
    """Level the table seen through ``extrinsics`` (see :class:`CameraCorrection`).

    The plane is fitted (total least squares) to the points within ``band`` of the table in the
    calibrated pose, then refitted ``iters`` times (fewer once a refit keeps its points) to those
    within ``tol`` of the previous fit (the phantom's flanks, boxes and flying pixels drop out).

    Raises
    ------
    SceneError : fewer than 500 table points (no table in view)
    """
    dep = np.asarray(depth)
    d = as_array("depth", dep, shape=(intr.height, intr.width), dtype=np.float32 if dep.dtype == np.float32 else np.float64)
    t = as_array("extrinsics", extrinsics, shape=(4, 4))
    # every stride-th valid pixel in the base frame, as three coordinate columns (no (P, 3) copies)
    z = d[::stride, ::stride].astype(np.float64)
    ok = z > 0
    rx, ry = pixel_rays(np.arange(0, intr.width, stride), np.arange(0, intr.height, stride), intr)
    px, py, pz = ((((r[0] * rx[None, :] + r[1] * ry[:, None] + r[2]) * z) + r[3])[ok] for r in t[:3])
    sel = np.abs(pz - table_height) < band
    n, c = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, table_height])
    for _ in range(iters):
        if sel.sum() < 500:
            raise SceneError(f"depth: no table in view ({int(sel.sum())} points near the table plane)")
        n, c = _plane_fit(px[sel], py[sel], pz[sel])
        new = np.abs((px - c[0]) * n[0] + (py - c[1]) * n[1] + (pz - c[2]) * n[2]) < tol
        sel, same = new, np.array_equal(new, sel)
        if same:  # converged: every further refit fits these points again
            break
    rot = rotation_between(n, np.array([0.0, 0.0, 1.0]))
    o = np.asarray(extrinsics, dtype=float)[:3, 3]
    table_after = float(n @ (c - o) + o[2])  # the levelled table's height (rotation about o)
    out = np.eye(4)
    out[:3, :3] = rot @ np.asarray(extrinsics, dtype=float)[:3, :3]
    out[:3, 3] = o - np.array([0.0, 0.0, table_after - table_height])
    tilt = float(np.arccos(np.clip(n[2], -1.0, 1.0)))
    return CameraCorrection(extrinsics=out, tilt=tilt, offset=table_height - table_after, inliers=int(sel.sum()))


def scene_from_depth(depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, config: SceneConfig | None = None) -> Scene:
    """Table plane and phantom surface from a depth image.

    Parameters
    ----------
    depth : array, shape (H, W) float32, metres along the optical axis, 0 = invalid
    intr : Intrinsics
    extrinsics : array, shape (4, 4)
        base <- camera optical frame.
    config : SceneConfig, optional
        Grid stride, phantom and edge thresholds, the table's tilt bound, the RANSAC seed
        (default ``SceneConfig()``).

    Returns
    -------
    Scene (holes in the depth filled first, see :func:`fill_holes`) with ``table_height`` the median
    height of the table inliers (the fitted plane horizontal within ``config.max_tilt_deg``) and the
    phantom mesh of every grid cell whose four corners are valid and at least one above the table.

    Raises
    ------
    SceneError
        Too few valid pixels, or no horizontal table plane.
    """
    cfg = config if config is not None else SceneConfig()
    stride, min_height, max_edge, max_tilt_deg = cfg.stride, cfg.min_height, cfg.max_edge, cfg.max_tilt_deg
    dep = np.asarray(depth)  # float32 stays float32 (fill_holes works in float32 either way)
    d = fill_holes(as_array("depth", dep, shape=(intr.height, intr.width), dtype=np.float32 if dep.dtype == np.float32 else np.float64))
    t = as_array("extrinsics", extrinsics, shape=(4, 4))
    if cfg.level:
        t = level_camera(depth, intr, t).extrinsics
    pts_cam, uv = depth_to_points(d, intr, stride=1 if stride < 1 else int(stride))
    if len(pts_cam) < 100:
        raise SceneError(f"depth: only {len(pts_cam)} valid pixels, expected at least 100")
    pts = transform_points(t, pts_cam)
    n, off, inl = _ransac_plane(pts, np.random.default_rng(cfg.seed))
    tilt = np.degrees(np.arccos(np.clip(n[2], -1, 1)))
    if tilt > max_tilt_deg or inl.sum() < 0.2 * len(pts):
        raise SceneError(
            f"depth: no horizontal table plane found (best plane tilted {tilt:.1f} deg, "
            f"{inl.sum()} of {len(pts)} points)"
        )
    table = float(median(pts[inl, 2]))
    # grid of the strided pixels: index every valid point by its (row, col) in the strided grid
    rows, cols = (intr.height + stride - 1) // stride, (intr.width + stride - 1) // stride
    grid = np.full((rows, cols), -1, dtype=np.int64)
    grid[uv[:, 1] // stride, uv[:, 0] // stride] = np.arange(len(pts))
    above = pts[:, 2] - table > min_height
    c00, c01, c10, c11 = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]
    valid = (c00 >= 0) & (c01 >= 0) & (c10 >= 0) & (c11 >= 0)
    any_above = valid & (above[c00] | above[c01] | above[c10] | above[c11])
    a, b, c, e = c00[any_above], c01[any_above], c10[any_above], c11[any_above]
    faces = np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, e])])
    if len(faces):
        tri = pts[faces]
        edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        faces = faces[edges <= max_edge]
    used = np.flatnonzero(np.bincount(faces.reshape(-1), minlength=len(pts)))  # np.unique(faces), sorted
    remap = np.full(len(pts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Scene(table, pts[used], remap[faces], source="depth")
