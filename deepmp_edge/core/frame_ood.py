"""Frame-level out-of-distribution gate: is this RGB-D frame like the frames the zoo was trained on?

The autoencoder score inside each ONNX model measures how well the *image* reconstructs; simple
frames (a bare table, a box, a hand) reconstruct better than phantoms, so that score cannot refuse
them (AUROC 0.08-0.40 on such frames, issue 11). This gate is a density model of the training
frames themselves, pure numpy (every frame first subsampled by ``config.stride``):

1. :func:`frame_features`: one vector per RGB-D frame, two parts:

   - the *grid*: the frame block-averaged to ``rows x cols`` cells, colour in [0, 1] and the height
     above the table (:func:`table_heights`) in ``depth_scale`` units per metre (G = 4 rows cols);
   - the *descriptor* (:func:`frame_descriptor`): what the object on the table looks like wherever
     it lies: its area profile over height levels, its colour and darkest part, the table's colour,
     invalid-depth and dark shares (:data:`N_DESCRIPTOR` values).

2. :func:`fit_frame_ood` on training frames: PCA of the grid (``components`` directions) and a
   Gaussian of the descriptor (each feature standardised with a floor on its sd,
   :data:`DESCRIPTOR_SD_FLOOR`, the correlation matrix shrunk towards the identity by ``shrinkage``).
3. :func:`frame_ood_parts`: three statistics, :data:`PARTS`:

   - ``grid mahalanobis``: sum_k z_k^2 / lambda_k / K inside the principal subspace;
   - ``grid residual``: ||x - mean - P^T z||^2, what the subspace cannot explain;
   - ``descriptor``: the descriptor's squared Mahalanobis distance / its length. A bare table,
     a box or a flat hand lies far from every phantom here (no dome, a flat top, 2 cm high),
     although its image reconstructs well and lies *near* the grid mean.

   :func:`frame_ood_scores`: each statistic divided by its median over the fitting frames; the
   score is the largest of the three (about 1 for a typical training frame).
4. :func:`calibrate`: the threshold is the conformal ``quantile`` of the scores of validation
   frames (never the fitting frames): the :func:`conformal_rank`-th smallest, so a new in-domain
   frame is refused with probability at most ``1 - quantile`` on average over the validation
   draw; the benchmark measures it again on independent frames.

The committed gate (issue 10): descriptor 2, fitted on 947 frames, threshold 4.11 = the largest
of 716 validation scores (conformal quantile 0.998: expected false-refusal rate 0.14 %, 95 % of
validation draws give at most 0.51 %). On 800 fresh training-domain frames (seeds 81002, 81003)
it refuses none (0 % [0, 0.48]); the format-1 gate (threshold 5.14) refused 2 of them.

:class:`FrameOODModel` converts to and from named arrays (:meth:`FrameOODModel.to_arrays`,
:meth:`FrameOODModel.from_arrays`) for the statistics file the zoo ships; reading and checking that
file is :mod:`deepmp_edge.io.frame_gate` (this module does no I/O).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from deepmp_edge.core.validate import as_array

__all__ = ["FrameOODConfig", "FrameOODModel", "PARTS", "HEIGHT_LEVELS", "N_DESCRIPTOR", "DESCRIPTOR_SD_FLOOR",
           "block_mean", "table_heights", "frame_descriptor", "frame_features", "fit_frame_ood", "frame_ood_parts",
           "frame_ood_scores", "calibrate", "conformal_rank", "largest_object", "FORMAT"]

#: Version of the statistics layout (:meth:`FrameOODModel.to_arrays`): 2 adds ``descriptor``
#: (the descriptor's version); a format-1 file is read with descriptor 1.
FORMAT = 2
FORMATS = (1, 2)
#: The three statistics of :func:`frame_ood_parts`, in column order.
PARTS = ("grid mahalanobis", "grid residual", "descriptor")


@dataclass(frozen=True)
class FrameOODConfig:
    """How frames become features and how the density model is fitted.

    Attributes
    ----------
    rows, cols : int, the grid (the frame's aspect ratio: 480 x 640 -> 24 x 32)
    depth_scale : float, grid feature units per metre of height (10: 5 cm of dome = 0.5, like colour)
    components : int, principal directions of the grid kept
    shrinkage : float in [0, 1), weight of the identity in the descriptor's correlation matrix
    stride : int, the frame is subsampled by this before anything else (2: 240 x 320)
    quantile : float, conformal validation quantile that sets the threshold (0.998: at most 0.2 %
        false refusals on average; needs at least 499 validation frames)
    descriptor : int, the descriptor's version: 2 (default) summarises the largest object on the
        table (:func:`largest_object`); 1, of format-1 statistics files, every pixel higher than
        :data:`OBJECT_HEIGHT` (distractor boxes included)
    """

    rows: int = 24
    cols: int = 32
    depth_scale: float = 10.0
    components: int = 24
    shrinkage: float = 0.1
    stride: int = 2
    quantile: float = 0.998
    descriptor: int = 2

    def __post_init__(self) -> None:
        if self.rows < 2 or self.cols < 2:
            raise ValueError(f"rows, cols: expected >= 2, got {self.rows}, {self.cols}")
        if not self.depth_scale > 0:
            raise ValueError(f"depth_scale: expected > 0, got {self.depth_scale}")
        if self.components < 1:
            raise ValueError(f"components: expected >= 1, got {self.components}")
        if not 0.0 <= self.shrinkage < 1.0:
            raise ValueError(f"shrinkage: expected in [0, 1), got {self.shrinkage}")
        if self.stride < 1:
            raise ValueError(f"stride: expected >= 1, got {self.stride}")
        if not 0.5 <= self.quantile < 1.0:
            raise ValueError(f"quantile: expected in [0.5, 1), got {self.quantile}")
        if self.descriptor not in (1, 2):
            raise ValueError(f"descriptor: expected 1 or 2, got {self.descriptor}")

    @property
    def n_grid(self) -> int:
        return 4 * self.rows * self.cols

    @property
    def n_features(self) -> int:
        return self.n_grid + N_DESCRIPTOR


@dataclass(frozen=True)
class FrameOODModel:
    """A fitted frame density model.

    Attributes
    ----------
    config : FrameOODConfig
    mean : array, shape (G,), mean training grid
    basis : array, shape (K, G), orthonormal principal directions of the grid (rows)
    variances : array, shape (K,), training variance along each direction (> 0)
    desc_mean, desc_scale : arrays, shape (N,), descriptor mean and (floored) sd
    desc_precision : array, shape (N, N), inverse of the shrunk descriptor correlation matrix
    refs : array, shape (3,), medians of the :data:`PARTS` statistics over the fitting frames
    threshold : float or None, score above which a frame is refused (None until :func:`calibrate`)
    n_fit, n_val : int, frames used to fit and to calibrate
    """

    config: FrameOODConfig
    mean: np.ndarray
    basis: np.ndarray
    variances: np.ndarray
    desc_mean: np.ndarray
    desc_scale: np.ndarray
    desc_precision: np.ndarray
    refs: np.ndarray
    threshold: float | None = None
    n_fit: int = 0
    n_val: int = 0

    _ARRAYS = ("mean", "basis", "variances", "desc_mean", "desc_scale", "desc_precision", "refs")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The model as named arrays (for an ``.npz``); :meth:`from_arrays` inverts it."""
        c = self.config
        out = {k: np.asarray(getattr(self, k), np.float64) for k in self._ARRAYS}
        out.update({
            "format": np.array(FORMAT, np.int64),
            "grid": np.array([c.rows, c.cols, c.stride], np.int64),
            "scalars": np.array([c.depth_scale, c.shrinkage, c.quantile], np.float64),
            "threshold": np.array(np.nan if self.threshold is None else self.threshold, np.float64),
            "counts": np.array([self.n_fit, self.n_val], np.int64),
            "descriptor": np.array(c.descriptor, np.int64),
        })
        return out

    @classmethod
    def from_arrays(cls, arrays: dict) -> "FrameOODModel":
        """Rebuild from :meth:`to_arrays`'s arrays; raises ValueError on a wrong layout or values."""
        need = ("format", "grid", "scalars", "threshold", "counts", *cls._ARRAYS)
        missing = [k for k in need if k not in arrays]
        if missing:
            raise ValueError(f"frame OOD statistics: missing {', '.join(missing)}")
        fmt = int(np.asarray(arrays["format"]))
        if fmt not in FORMATS:
            raise ValueError(f"frame OOD statistics: format {fmt}, expected one of {FORMATS}")
        if fmt >= 2 and "descriptor" not in arrays:
            raise ValueError("frame OOD statistics: missing descriptor")
        version = int(np.asarray(arrays["descriptor"])) if fmt >= 2 else 1
        rows, cols, stride = (int(v) for v in as_array("grid", arrays["grid"], shape=(3,)))
        depth_scale, shrinkage, quantile = (float(v) for v in as_array("scalars", arrays["scalars"], shape=(3,)))
        basis = as_array("basis", arrays["basis"], ndim=2)
        cfg = FrameOODConfig(rows=rows, cols=cols, depth_scale=depth_scale, components=int(basis.shape[0]),
                             shrinkage=shrinkage, stride=stride, quantile=quantile, descriptor=version)
        g, n = cfg.n_grid, N_DESCRIPTOR
        vals = {
            "mean": as_array("mean", arrays["mean"], shape=(g,)),
            "basis": as_array("basis", basis, shape=(cfg.components, g)),
            "variances": as_array("variances", arrays["variances"], shape=(cfg.components,)),
            "desc_mean": as_array("desc_mean", arrays["desc_mean"], shape=(n,)),
            "desc_scale": as_array("desc_scale", arrays["desc_scale"], shape=(n,)),
            "desc_precision": as_array("desc_precision", arrays["desc_precision"], shape=(n, n)),
            "refs": as_array("refs", arrays["refs"], shape=(len(PARTS),)),
        }
        if np.any(vals["variances"] <= 0) or np.any(vals["desc_scale"] <= 0) or np.any(vals["refs"] <= 0):
            raise ValueError("frame OOD statistics: variances, scales and references must be > 0")
        thr = float(np.asarray(arrays["threshold"]))
        n_fit, n_val = (int(v) for v in as_array("counts", arrays["counts"], shape=(2,)))
        return cls(cfg, **vals, threshold=None if not np.isfinite(thr) else thr, n_fit=n_fit, n_val=n_val)


def block_mean(values: np.ndarray, valid: np.ndarray, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``values`` over the ``valid`` pixels of each cell of a rows x cols grid.

    Parameters
    ----------
    values : array, shape (H, W, C)
    valid : array of bool, shape (H, W)

    Returns
    -------
    means : array, shape (rows, cols, C) (0 in cells without a valid pixel)
    counts : array, shape (rows, cols), valid pixels per cell
    """
    h, w = valid.shape
    if h < rows or w < cols:
        raise ValueError(f"frame: expected at least {rows} x {cols} pixels, got {h} x {w}")
    ri = (np.arange(h) * rows) // h  # cell row of each pixel row
    ci = (np.arange(w) * cols) // w
    cell = (ri[:, None] * cols + ci[None, :]).ravel()
    m = valid.ravel().astype(float)
    counts = np.bincount(cell, weights=m, minlength=rows * cols)
    v = values.reshape(h * w, -1)
    sums = np.stack([np.bincount(cell, weights=v[:, k] * m, minlength=rows * cols) for k in range(v.shape[1])], axis=1)
    means = np.divide(sums, counts[:, None], out=np.zeros_like(sums), where=counts[:, None] > 0)
    return means.reshape(rows, cols, -1), counts.reshape(rows, cols)


#: Height levels (metres above the table) of the descriptor's area profile.
HEIGHT_LEVELS = (0.004, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07)
#: Pixels at least this high (metres) are the "object" whose colour the descriptor summarises.
OBJECT_HEIGHT = 0.02
#: The descriptor's object is the largest connected region higher than this (metres): the phantom,
#: not the distractor boxes (up to 4 cm high in training) or the gripper elsewhere in the frame.
COMPONENT_HEIGHT = 0.008
#: Floor of the descriptor's area shares (version 2): 3e-4 is 23 pixels of the 240 x 320 frame, so
#: a few flying pixels or the nipple's tip above a level do not count (version 1 floored at 1e-5:
#: 1-2 pixels of a 64 mm dome above 70 mm made a validation frame score 9.7, issue 10).
AREA_FLOOR = 3e-4
N_DESCRIPTOR = len(HEIGHT_LEVELS) + 14


def table_heights(depth: np.ndarray, stride: int = 4, iterations: int = 5) -> np.ndarray:
    """Height of every pixel above the table, from the depth image alone.

    The table is a plane, so its inverse depth is linear in the pixel coordinates (pinhole
    camera): ``1/z = a u + b v + c``, fitted by least squares on every ``stride``-th valid pixel
    and refitted ``iterations`` times on the pixels within max(4 mm, 2.5 MAD) of the plane (the
    phantom, boxes and holes drop out). The height is the plane's depth minus the pixel's, along
    the optical axis (the home camera looks nearly straight down).

    Parameters
    ----------
    depth : array, shape (H, W), metres, 0 or non-finite where invalid

    Returns
    -------
    heights : array, shape (H, W), metres (NaN where the depth is invalid; all NaN when fewer
        than 100 pixels are valid)
    """
    d = np.asarray(depth, dtype=float)
    if d.ndim != 2:
        raise ValueError(f"depth: expected shape (H, W), got {d.shape}")
    h, w = d.shape
    ok = np.isfinite(d) & (d > 0)
    out = np.full(d.shape, np.nan)
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    sub = ok[::stride, ::stride]
    if sub.sum() < 100:
        return out
    u, v, z = us[sub].astype(float) / w, vs[sub].astype(float) / h, d[::stride, ::stride][sub]
    a = np.stack([u, v, np.ones_like(u)], axis=1)
    keep = np.ones(len(z), bool)
    coef = np.zeros(3)
    for _ in range(iterations):
        if keep.sum() < 50:
            break
        coef, *_ = np.linalg.lstsq(a[keep], 1.0 / z[keep], rcond=None)
        zp = 1.0 / np.maximum(a @ coef, 1e-6)
        r = zp - z
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        keep = np.abs(r) < max(0.004, 2.5 * 1.4826 * mad)
    vv, uu = np.mgrid[0:h, 0:w]
    plane = 1.0 / np.maximum(coef[0] * uu / w + coef[1] * vv / h + coef[2], 1e-6)
    out[ok] = (plane - d)[ok]
    return out


def frame_descriptor(rgb: np.ndarray, depth: np.ndarray, stride: int = 2, version: int = 2) -> np.ndarray:
    """Where-ever-it-is summary of the object on the table (invariant to its position and yaw).

    ``version`` 2 (the default): the *object* is the largest connected region higher than
    :data:`COMPONENT_HEIGHT` (:func:`largest_object`: the phantom, not a distractor box or the
    gripper elsewhere in the frame); version 1 (format-1 statistics files): every pixel.

    - area profile: log10 of the share of valid pixels of the object higher than each of
      :data:`HEIGHT_LEVELS` above the table (a dome's cross sections shrink smoothly; a box is
      flat-topped; a bare table has none), floored at :data:`AREA_FLOOR` (version 1: 1e-5)
      (``len(HEIGHT_LEVELS)`` values);
    - the object's pixels at least :data:`OBJECT_HEIGHT` high: mean and sd of R, G, B, and the
      5 % and 50 % quantiles of their luminance (the areola and nipple are the darkest part), 8 values;
    - the table (pixels within 3 mm of it): mean R, G, B, 3 values; the share of invalid depth,
      the share of the image that is dark (luminance < 0.12: gripper tips, shadows), and the 99th
      percentile of the object's height (version 1: of every pixel's; m), 3 values.

    Why version 2 (issue 10): the in-domain frames the version-1 gate refused were refused by
    the descriptor, because a distractor box 2-4 cm high (training draws up to two) joined the
    object's colour statistics (A_008 of data/rtp-rgbd: a purple box, object green sd 4 sd off,
    score 5.21 > 5.14).

    Parameters
    ----------
    rgb : array, shape (H, W, 3), uint8; depth : array, shape (H, W), metres
    stride : int, subsampling of the frame first

    Returns
    -------
    descriptor : array, shape (:data:`N_DESCRIPTOR`,), float64
    """
    col, d = _subsample(rgb, depth, stride)
    return (_descriptor if version == 2 else _descriptor_v1)(col, table_heights(d, stride=2))


def largest_object(ht: np.ndarray, level: float = COMPONENT_HEIGHT) -> np.ndarray:
    """Mask (H, W) of the largest connected region standing more than ``level`` above the table.

    The height map is median-filtered (3 x 3) first, so a flying pixel neither joins two objects
    nor stands alone; the mask keeps only pixels with a valid height. All False when nothing
    stands on the table.

    Parameters
    ----------
    ht : array, shape (H, W), metres above the table, NaN where invalid (:func:`table_heights`)
    """
    import cv2

    ok = np.isfinite(ht)
    filled = cv2.medianBlur(np.where(ok, ht, 0.0).astype(np.float32), 3)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((filled > level).astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(ht.shape, bool)
    return (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))) & ok


def _descriptor(col: np.ndarray, ht: np.ndarray) -> np.ndarray:
    ok = np.isfinite(ht)
    n_ok = max(int(ok.sum()), 1)
    hv = np.where(ok, ht, -1.0)
    big = largest_object(ht)  # the phantom (distractor boxes and the gripper are other regions)
    hb = np.where(big, hv, -1.0)
    profile = [np.log10(max(np.sum(hb > t) / n_ok, AREA_FLOOR)) for t in HEIGHT_LEVELS]
    lum = col @ np.array([0.299, 0.587, 0.114])
    obj = big & (hv >= OBJECT_HEIGHT)
    if obj.sum() >= 20:
        oc = col[obj]
        ol = lum[obj]
        colour = [*oc.mean(axis=0), *oc.std(axis=0), float(np.quantile(ol, 0.05)), float(np.quantile(ol, 0.5))]
    else:  # no object: the colour of "nothing", far from any phantom's
        colour = [0.0] * 8
    tab = ok & (np.abs(hv) < 0.003)
    table = list(col[tab].mean(axis=0)) if tab.sum() >= 20 else [0.0, 0.0, 0.0]
    top = float(np.quantile(ht[big], 0.99)) if big.sum() >= 20 else 0.0
    extra = [1.0 - ok.mean(), float(np.mean(lum < 0.12)), top]
    return np.array([*profile, *colour, *table, *extra], dtype=float)


def _descriptor_v1(col: np.ndarray, ht: np.ndarray) -> np.ndarray:
    """The format-1 descriptor: the "object" is every pixel higher than :data:`OBJECT_HEIGHT`
    (distractor boxes up to 4 cm high and the gripper join the phantom's colour and area)."""
    ok = np.isfinite(ht)
    n_ok = max(int(ok.sum()), 1)
    hv = np.where(ok, ht, -1.0)
    profile = [np.log10(max(np.sum(hv > t) / n_ok, 1e-5)) for t in HEIGHT_LEVELS]
    lum = col @ np.array([0.299, 0.587, 0.114])
    obj = hv >= OBJECT_HEIGHT
    if obj.sum() >= 20:
        oc = col[obj]
        ol = lum[obj]
        colour = [*oc.mean(axis=0), *oc.std(axis=0), float(np.quantile(ol, 0.05)), float(np.quantile(ol, 0.5))]
    else:
        colour = [0.0] * 8
    tab = ok & (np.abs(hv) < 0.003)
    table = list(col[tab].mean(axis=0)) if tab.sum() >= 20 else [0.0, 0.0, 0.0]
    top = float(np.quantile(ht[ok], 0.99)) if ok.any() else 0.0
    extra = [1.0 - ok.mean(), float(np.mean(lum < 0.12)), top]
    return np.array([*profile, *colour, *table, *extra], dtype=float)


#: Floor on each descriptor feature's sd (its resolution): log10 area shares, colours in [0, 1],
#: shares, metres. A feature that never varies in training (no training dome reaches 7 cm) must
#: not turn one noisy pixel into a refusal.
DESCRIPTOR_SD_FLOOR = np.array([0.05] * len(HEIGHT_LEVELS) + [0.02] * 14)
DESCRIPTOR_SD_FLOOR[-3:] = (0.005, 0.005, 0.002)


def _subsample(rgb: np.ndarray, depth: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb: expected shape (H, W, 3), got {img.shape}")
    d = np.asarray(depth, dtype=float)
    if d.shape != img.shape[:2]:
        raise ValueError(f"depth: expected shape {img.shape[:2]}, got {d.shape}")
    col = img[::stride, ::stride].astype(float)
    if img.dtype == np.uint8:
        col /= 255.0
    return col, d[::stride, ::stride]


def frame_features(rgb: np.ndarray, depth: np.ndarray, config: FrameOODConfig = FrameOODConfig()) -> np.ndarray:
    """Features of one RGB-D frame: the grid then the descriptor (see the module docstring).

    Parameters
    ----------
    rgb : array, shape (H, W, 3), uint8 (or float in [0, 1])
    depth : array, shape (H, W), metres, 0 or non-finite where invalid

    Returns
    -------
    features : array, shape (config.n_features,), float64: colour cells (rows, cols, 3), height
        cells (rows, cols), then the :data:`N_DESCRIPTOR` descriptor values
    """
    col, d = _subsample(rgb, depth, config.stride)
    ht = table_heights(d, stride=2)
    r, c = config.rows, config.cols
    colour, _ = block_mean(col, np.ones(d.shape, bool), r, c)
    ok = np.isfinite(ht)
    hm, counts = block_mean(np.where(ok, ht, 0.0)[..., None], ok, r, c)
    height = config.depth_scale * np.where(counts > 0, hm[..., 0], 0.0)
    desc = (_descriptor if config.descriptor == 2 else _descriptor_v1)(col, ht)
    return np.concatenate([colour.ravel(), height.ravel(), desc])


def _check_features(features: np.ndarray, n_features: int) -> np.ndarray:
    x = as_array("features", features, ndim=2)
    if x.shape[1] != n_features:
        raise ValueError(f"features: expected (n, {n_features}), got {x.shape}")
    return x


def frame_ood_parts(model: FrameOODModel, features: np.ndarray) -> np.ndarray:
    """The three raw statistics (:data:`PARTS`) of each frame.

    Parameters
    ----------
    features : array, shape (n, D) (:func:`frame_features` rows)

    Returns
    -------
    parts : array, shape (n, 3): grid Mahalanobis / K, grid residual, descriptor Mahalanobis / N
    """
    x = _check_features(features, model.config.n_features)
    g = x[:, : model.config.n_grid] - model.mean
    z = g @ model.basis.T
    maha = np.sum(z ** 2 / model.variances, axis=1) / len(model.variances)
    resid = np.maximum(np.sum(g ** 2, axis=1) - np.sum(z ** 2, axis=1), 0.0)
    u = (x[:, model.config.n_grid:] - model.desc_mean) / model.desc_scale
    desc = np.einsum("ij,jk,ik->i", u, model.desc_precision, u) / len(model.desc_mean)
    return np.stack([maha, resid, desc], axis=1)


def frame_ood_scores(model: FrameOODModel, features: np.ndarray) -> np.ndarray:
    """Score of each frame: the largest of its :data:`PARTS` statistics over their training medians.

    Returns
    -------
    scores : array, shape (n,), about 1 for a typical training frame; larger = less like them
    """
    return np.max(frame_ood_parts(model, features) / model.refs, axis=1)


def fit_frame_ood(features: np.ndarray, config: FrameOODConfig = FrameOODConfig()) -> FrameOODModel:
    """Density model of training-frame features (threshold not yet set: :func:`calibrate`).

    Parameters
    ----------
    features : array, shape (n, D), n > components + 1, training-domain frames only

    Returns
    -------
    FrameOODModel with ``threshold`` None
    """
    x = _check_features(features, config.n_features)
    n = len(x)
    if n <= max(config.components, N_DESCRIPTOR) + 1:
        raise ValueError(f"features: expected more than {max(config.components, N_DESCRIPTOR) + 1} frames, got {n}")
    if not np.all(np.isfinite(x)):
        raise ValueError("features: contains NaN or infinite values")
    g = x[:, : config.n_grid]
    mean = g.mean(axis=0)
    _, s, vt = np.linalg.svd(g - mean, full_matrices=False)
    k = config.components
    var = s[:k] ** 2 / (n - 1)
    var = np.maximum(var, max(float(var[0]) * 1e-9, 1e-12))
    dx = x[:, config.n_grid:]
    dmean = dx.mean(axis=0)
    dscale = np.maximum(dx.std(axis=0, ddof=1), DESCRIPTOR_SD_FLOOR)
    u = (dx - dmean) / dscale
    corr = (u.T @ u) / (n - 1)
    corr = (1.0 - config.shrinkage) * corr + config.shrinkage * np.eye(len(corr))
    prec = np.linalg.inv(corr)
    model = FrameOODModel(config, mean, vt[:k].copy(), var, dmean, dscale, prec, np.ones(len(PARTS)), None, n, 0)
    refs = np.maximum(np.median(frame_ood_parts(model, x), axis=0), 1e-12)
    return replace(model, refs=refs)


def conformal_rank(n: int, quantile: float) -> int:
    """The rank k (1-based, ascending) of the validation score used as threshold:
    k = ceil((n + 1) quantile). For a new frame exchangeable with the n validation frames,
    P(score > k-th smallest) <= (n + 1 - k) / (n + 1) <= 1 - quantile (split conformal).

    Raises ValueError when k > n (too few frames for this quantile: n >= quantile / (1 - quantile)).
    """
    k = int(np.ceil((n + 1) * float(quantile) - 1e-9))
    if k > n:
        raise ValueError(f"val_features: {n} frames are too few for the quantile {quantile} "
                         f"(need at least {int(np.ceil(quantile / (1 - quantile) - 1e-9))})")
    return max(k, 1)


def calibrate(model: FrameOODModel, val_features: np.ndarray, quantile: float | None = None) -> FrameOODModel:
    """Set the threshold to the conformal ``quantile`` (default the config's) of validation-frame
    scores: the :func:`conformal_rank`-th smallest, so a new in-domain frame is refused with
    probability at most ``1 - quantile`` (its expectation over the validation draw).

    Parameters
    ----------
    val_features : array, shape (m, D), m >= 20 frames of the training domain NOT used by
        :func:`fit_frame_ood`, and at least ``quantile / (1 - quantile)``
    """
    q = model.config.quantile if quantile is None else float(quantile)
    if not 0.5 <= q < 1.0:
        raise ValueError(f"quantile: expected in [0.5, 1), got {q}")
    s = frame_ood_scores(model, val_features)
    if len(s) < 20:
        raise ValueError(f"val_features: expected at least 20 frames, got {len(s)}")
    k = conformal_rank(len(s), q)
    return replace(model, config=replace(model.config, quantile=q), threshold=float(np.sort(s)[k - 1]),
                   n_val=int(len(s)))
