"""The palpation scene in the robot base frame: a table and an analytic silicone breast phantom.

The table top is the plane ``z = TABLE_HEIGHT`` (the robot base height). The phantom is a smooth
elliptical dome on the table (optionally on a square silicone base plate) described by an
analytic height field, so demonstrations can follow its surface exactly and the renderer can
ray-cast it:

.. math::

    h(x, y) = z_0 + H (1 - s^2)^2 + h_n \\exp(-r^2 / (2 \\sigma_n^2)), \\qquad
    s^2 = (x_l / a(x_l))^2 + (y_l / b)^2 \\le 1

with ``(x_l, y_l)`` the point in the phantom frame (origin at the apex, rotated by the
phantom's yaw), ``a(x_l)`` the dome's semi-axis along x (``semi_a`` in front, ``semi_a_back``
behind the apex: an asymmetric, ptotic breast whose apex sits off the footprint's centre; the
two halves meet with a continuous gradient), ``b`` the semi-axis along y, ``H`` its height,
``z_0`` the base-plate thickness (0 without a plate) and the Gaussian the nipple bump at the
apex. The dome meets its support tangentially at ``s = 1``. The slight ellipticity (a != b)
makes the yaw visible.

All lengths are metres, angles radians.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "TABLE_HEIGHT",
    "Phantom",
    "surface_height",
    "surface_gradient",
    "surface_normal",
    "surface_point",
    "patch_normal",
    "edge_distance",
    "phantom_mesh",
    "box_mesh",
    "phantom_albedo",
]

#: Height of the table top in the base frame (the robot stands on the table).
TABLE_HEIGHT = 0.0


@dataclass(frozen=True)
class Phantom:
    """Pose and shape of the breast phantom on the table.

    Attributes
    ----------
    x, y : float
        Dome centre (the nipple) in the base frame, metres.
    yaw : float
        Rotation of the phantom frame about the base z axis, radians.
    semi_a, semi_b : float
        Dome semi-axes along the phantom's +x and y axes (14 x 13 cm footprint by default).
    semi_a_back : float or None
        Semi-axis along the phantom's -x axis (None: ``semi_a``, a symmetric dome).
    height : float
        Dome height H above its support, without the nipple.
    nipple_height, nipple_sigma : float
        Height and Gaussian radius of the nipple bump.
    areola_radius : float
        Radius of the darker areola around the apex (3.5 cm across by default).
    areola_contrast : float
        How much darker the areola and nipple are than the skin, 1 = the default brown areola,
        0 = none (one-colour silicone).
    areola_tone : tuple of 3 float
        Areola albedo as a fraction of the skin's at full contrast.
    base_half : float or None
        Half side of a square base plate under the dome (the RTP-RGB "corner" landmark); None
        for a dome directly on the table.
    base_thickness : float
        Thickness of the base plate (unused without a plate).
    skin : tuple of 3 float
        Linear RGB albedo of the skin in [0, 1].
    """

    x: float
    y: float
    yaw: float = 0.0
    semi_a: float = 0.072
    semi_b: float = 0.066
    height: float = 0.056
    nipple_height: float = 0.005
    nipple_sigma: float = 0.0045
    areola_radius: float = 0.0175
    semi_a_back: float | None = None
    areola_contrast: float = 1.0
    areola_tone: tuple[float, float, float] = (0.62, 0.45, 0.40)
    base_half: float | None = None
    base_thickness: float = 0.012
    skin: tuple[float, float, float] = (0.80, 0.57, 0.45)

    def __post_init__(self) -> None:
        for name in ("x", "y", "yaw", "semi_a", "semi_b", "height", "nipple_height", "nipple_sigma"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Phantom.{name}: expected a finite value, got {getattr(self, name)}")
        if min(self.semi_a, self.semi_b, self.height, self.nipple_sigma) <= 0:
            raise ValueError("Phantom: semi_a, semi_b, height and nipple_sigma must be positive")
        if self.semi_a_back is not None and not (np.isfinite(self.semi_a_back) and self.semi_a_back > 0):
            raise ValueError(f"Phantom.semi_a_back: expected a positive value or None, got {self.semi_a_back}")
        if not 0.0 <= self.areola_contrast <= 1.0:
            raise ValueError(f"Phantom.areola_contrast: expected a value in [0, 1], got {self.areola_contrast}")
        if self.base_half is not None and self.base_half < max(self.semi_a, self.semi_b, self.semi_back):
            raise ValueError(f"Phantom.base_half: expected >= the dome's semi-axes, got {self.base_half}")
        object.__setattr__(self, "skin", tuple(float(c) for c in self.skin))
        object.__setattr__(self, "areola_tone", tuple(float(c) for c in self.areola_tone))

    @property
    def semi_back(self) -> float:
        """Semi-axis along the phantom's -x axis."""
        return float(self.semi_a if self.semi_a_back is None else self.semi_a_back)

    @property
    def max_semi(self) -> float:
        """The largest semi-axis (a circle of this radius about the apex holds the dome)."""
        return float(max(self.semi_a, self.semi_b, self.semi_back))

    @property
    def base_top(self) -> float:
        """Height z_0 of the dome's support (table top or base-plate top)."""
        return TABLE_HEIGHT + (self.base_thickness if self.base_half is not None else 0.0)

    @property
    def nipple(self) -> np.ndarray:
        """The nipple apex in the base frame, shape (3,)."""
        return np.array([self.x, self.y, self.base_top + self.height + self.nipple_height])

    @property
    def rotation(self) -> np.ndarray:
        """2-D rotation phantom -> base, shape (2, 2)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    @property
    def top(self) -> float:
        """Highest point of the phantom (the nipple apex height)."""
        return float(self.nipple[2])

    @property
    def footprint_radius(self) -> float:
        """Radius of a circle about (x, y) containing the whole phantom."""
        if self.base_half is not None:
            return float(self.base_half * np.sqrt(2.0))
        return self.max_semi

    def corners(self) -> np.ndarray:
        """Top corners of the base plate in the base frame, shape (4, 3), counter-clockwise from
        the phantom's (+x, +y) corner. Raises ValueError without a plate."""
        if self.base_half is None:
            raise ValueError("Phantom.corners: this phantom has no base plate")
        h = self.base_half
        local = np.array([[h, h], [-h, h], [-h, -h], [h, -h]])
        xy = local @ self.rotation.T + [self.x, self.y]
        return np.column_stack([xy, np.full(4, self.base_top)])

    def to_local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base-frame (x, y) -> phantom-frame (x_l, y_l), any matching shapes."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = np.asarray(x, float) - self.x, np.asarray(y, float) - self.y
        return c * dx + s * dy, -s * dx + c * dy

    def to_dict(self) -> dict:
        d = asdict(self)
        d["skin"] = list(self.skin)
        d["areola_tone"] = list(self.areola_tone)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Phantom":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: (tuple(v) if k in ("skin", "areola_tone") else v) for k, v in d.items() if k in known})


def _dome_terms(ph: Phantom, x: np.ndarray, y: np.ndarray):
    xl, yl = ph.to_local(x, y)
    a = np.where(xl >= 0.0, ph.semi_a, ph.semi_back)
    s2 = (xl / a) ** 2 + (yl / ph.semi_b) ** 2
    inside = s2 < 1.0
    one = np.where(inside, 1.0 - s2, 0.0)
    r2 = xl**2 + yl**2
    nip = ph.nipple_height * np.exp(-r2 / (2.0 * ph.nipple_sigma**2))
    return xl, yl, one, nip, inside, a


def surface_height(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height of the scene's top surface (phantom or table) at base-frame (x, y).

    Parameters
    ----------
    x, y : arrays of one shape (or scalars), metres

    Returns
    -------
    z : array of that shape, metres (``TABLE_HEIGHT`` off the phantom)
    """
    xl, yl, one, nip, inside, _ = _dome_terms(ph, x, y)
    z = ph.base_top + ph.height * one**2 + nip
    if ph.base_half is None:
        return np.where(inside, z, TABLE_HEIGHT)
    on_plate = (np.abs(xl) <= ph.base_half) & (np.abs(yl) <= ph.base_half)
    return np.where(inside, z, np.where(on_plate, ph.base_top, TABLE_HEIGHT))


def surface_gradient(ph: Phantom, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic gradient (dz/dx, dz/dy) of :func:`surface_height` in the base frame."""
    xl, yl, one, nip, inside, a = _dome_terms(ph, x, y)
    gxl = -4.0 * ph.height * one * xl / a**2 - nip * xl / ph.nipple_sigma**2
    gyl = -4.0 * ph.height * one * yl / ph.semi_b**2 - nip * yl / ph.nipple_sigma**2
    gxl, gyl = np.where(inside, gxl, 0.0), np.where(inside, gyl, 0.0)
    c, s = np.cos(ph.yaw), np.sin(ph.yaw)
    return c * gxl - s * gyl, s * gxl + c * gyl


def surface_normal(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unit outward normal of the top surface at base-frame (x, y), shape (..., 3)."""
    gx, gy = surface_gradient(ph, x, y)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def patch_normal(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Normal at the tactile patch's scale: the dome's normal without the nipple bump, (..., 3).

    The uSkin patch (about 2 cm) rests on the dome and the 5 mm nipple presses into it, so the
    contact frame's z axis follows this normal (it equals :func:`surface_normal` away from the
    nipple and at its apex).
    """
    xl, yl, one, _, inside, a = _dome_terms(ph, x, y)
    gxl = np.where(inside, -4.0 * ph.height * one * xl / a**2, 0.0)
    gyl = np.where(inside, -4.0 * ph.height * one * yl / ph.semi_b**2, 0.0)
    c, s = np.cos(ph.yaw), np.sin(ph.yaw)
    n = np.stack([-(c * gxl - s * gyl), -(s * gxl + c * gyl), np.ones_like(gxl)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def surface_point(ph: Phantom, x: float, y: float) -> np.ndarray:
    """The surface point above base-frame (x, y), shape (3,)."""
    return np.array([x, y, float(surface_height(ph, np.asarray(x), np.asarray(y)))])


def edge_distance(ph: Phantom, angle: np.ndarray) -> np.ndarray:
    """Distance from the centre to the dome's edge (s = 1) along base-frame direction ``angle``."""
    a = np.asarray(angle, float) - ph.yaw
    semi = np.where(np.cos(a) >= 0.0, ph.semi_a, ph.semi_back)
    return 1.0 / np.sqrt((np.cos(a) / semi) ** 2 + (np.sin(a) / ph.semi_b) ** 2)


def phantom_albedo(ph: Phantom, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear RGB albedo of the phantom surface at base-frame (x, y), shape (..., 3).

    Skin everywhere, blending smoothly into a darker areola (``areola_tone``) within
    ``areola_radius`` and a darker nipple on the bump, both scaled by ``areola_contrast``
    (0: one colour).
    """
    xl, yl = ph.to_local(x, y)
    r = np.sqrt(xl**2 + yl**2)
    skin = np.asarray(ph.skin)
    c = ph.areola_contrast
    tone = np.asarray(ph.areola_tone)
    areola = skin * (1.0 - c * (1.0 - tone))
    nipple = skin * (1.0 - c * (1.0 - tone * np.array([0.48, 0.32, 0.29]) / np.array([0.62, 0.45, 0.40])))
    wa = 1.0 / (1.0 + np.exp((r - ph.areola_radius) / 0.0012))
    wn = 1.0 / (1.0 + np.exp((r - 1.1 * ph.nipple_sigma) / 0.0008))
    col = skin * (1 - wa)[..., None] + areola * wa[..., None]
    return col * (1 - wn)[..., None] + nipple * wn[..., None]


def phantom_mesh(ph: Phantom, rings: int = 24, segments: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle mesh of the phantom (dome, its bottom disk, and the base plate if any).

    The dome is sampled on ``rings`` elliptical rings (denser near the nipple) of ``segments``
    vertices each; the defaults give about 3,100 triangles without a plate.

    Returns
    -------
    vertices : array, shape (V, 3), base frame, metres
    faces : array, shape (F, 3) of int, counter-clockwise seen from outside
    """
    s = np.linspace(0.0, 1.0, rings + 1)[1:] ** 1.4  # ring parameters, apex excluded
    th = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    xl = (s[:, None] * np.where(np.cos(th) >= 0.0, ph.semi_a, ph.semi_back)[None]) * np.cos(th)[None]
    yl = (s[:, None] * ph.semi_b) * np.sin(th)[None]
    rot = ph.rotation
    xy = np.stack([xl, yl], -1) @ rot.T + [ph.x, ph.y]  # [rings, seg, 2]
    z = surface_height(ph, xy[..., 0], xy[..., 1])
    z[-1] = ph.base_top  # the edge ring lies on the support
    ring_v = np.concatenate([xy, z[..., None]], -1).reshape(-1, 3)
    apex = ph.nipple[None]
    bottom = np.array([[ph.x, ph.y, ph.base_top]])
    verts = [apex, ring_v, bottom]
    faces = []
    idx = lambda r, k: 1 + r * segments + (k % segments)  # noqa: E731
    for k in range(segments):
        faces.append((0, idx(0, k), idx(0, k + 1)))
    for r in range(rings - 1):
        for k in range(segments):
            a, b, c, d = idx(r, k), idx(r, k + 1), idx(r + 1, k), idx(r + 1, k + 1)
            faces += [(a, c, d), (a, d, b)]
    ib = 1 + rings * segments
    for k in range(segments):
        faces.append((ib, idx(rings - 1, k + 1), idx(rings - 1, k)))
    v = np.concatenate(verts)
    f = np.array(faces, dtype=np.int64)
    if ph.base_half is not None:
        bv, bf = box_mesh(ph.x, ph.y, ph.yaw, (2 * ph.base_half, 2 * ph.base_half, ph.base_thickness), TABLE_HEIGHT)
        f = np.concatenate([f, bf + len(v)])
        v = np.concatenate([v, bv])
    return v, f


def box_mesh(
    x: float, y: float, yaw: float, size: tuple[float, float, float], z0: float = TABLE_HEIGHT
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a yawed box standing on ``z0``: vertices (8, 3), faces (12, 3)."""
    lx, ly, lz = size
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[sx * lx / 2, sy * ly / 2, sz * lz] for sz in (0, 1) for sy in (-1, 1) for sx in (-1, 1)])
    v = np.column_stack([c * local[:, 0] - s * local[:, 1] + x, s * local[:, 0] + c * local[:, 1] + y, local[:, 2] + z0])
    f = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
         [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
        dtype=np.int64,
    )
    return v, f
