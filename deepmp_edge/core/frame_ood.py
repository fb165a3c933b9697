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

   - ``dome`` (format 3, issue 11): the squared Mahalanobis distance of a few descriptor values
     together, :data:`DOME_FEATURES` (the dome's area profile up to 60 mm, its top, its mean colour
     and median luminance, the invalid-depth share), under their own Gaussian (correlation shrunk by
     ``dome_shrinkage``), divided by their number. The 22-value descriptor statistic averages
     an object that is off in a few related values (a dome taller than training's, darker, seen
     with more holes) with the 14 that are not; this one does not. It closed the shift domain's
     tall-dome leak: on 26 development stress sets (1040 frames) the 16 frames the rest of the
     chain let through score 4.65-7.78 here, the 716 validation frames at most 3.13
     (``benchmarks/results/frame-gate-dome.md``).

   :func:`frame_ood_scores`: each statistic divided by its median over the fitting frames; the
   score is the largest of them (about 1 for a typical training frame).
4. :func:`calibrate`: the threshold is the conformal ``quantile`` of the scores of validation
   frames (never the fitting frames): the :func:`conformal_rank`-th smallest, so a new in-domain
   frame is refused with probability at most ``1 - quantile`` on average over the validation
   draw; the benchmark measures it again on independent frames.

The committed gate (issue 10; format 3 with the dome statistic, issue 11): descriptor 2, fitted
on 947 frames, threshold 4.11 = the largest of 716 validation scores (conformal quantile 0.998:
expected false-refusal rate 0.14 %, 95 % of validation draws give at most 0.51 %; the dome
statistic did not move it). On 800 fresh training-domain frames (seeds 81002, 81003) issue 10's
gate refused none (0 % [0, 0.48]); the format-1 gate (threshold 5.14) refused 2 of them.

:class:`FrameOODModel` converts to and from named arrays (:meth:`FrameOODModel.to_arrays`,
:meth:`FrameOODModel.from_arrays`) for the statistics file the zoo ships; reading and checking that
file is :mod:`deepmp_edge.io.frame_gate` (this module does no I/O).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from deepmp_edge.core.frame_descriptor import (
    AREA_FLOOR,
    COMPONENT_HEIGHT,
    DESCRIPTOR_NAMES,
    DESCRIPTOR_SD_FLOOR,
    DOME_FEATURES,
    HEIGHT_LEVELS,
    N_DESCRIPTOR,
    OBJECT_HEIGHT,
    descriptor_of,
    dome_index,
    frame_descriptor,
    largest_object,
    subsample,
    table_heights,
)
from deepmp_edge.core.order_stats import unique_sorted
from deepmp_edge.core.validate import as_array

__all__ = ["FrameOODConfig", "FrameOODModel", "PARTS", "HEIGHT_LEVELS", "N_DESCRIPTOR", "DESCRIPTOR_SD_FLOOR",
           "block_mean", "table_heights", "frame_descriptor", "frame_features", "fit_frame_ood", "frame_ood_parts",
           "frame_ood_scores", "calibrate", "conformal_rank", "largest_object", "FORMAT", "AREA_FLOOR", "COMPONENT_HEIGHT",
           "OBJECT_HEIGHT", "DOME_FEATURES", "DESCRIPTOR_NAMES", "dome_index"]

#: Version of the statistics layout (:meth:`FrameOODModel.to_arrays`): 2 adds ``descriptor``
#: (the descriptor's version); 3 adds the ``dome`` statistic's Gaussian (``dome_index``,
#: ``dome_mean``, ``dome_scale``, ``dome_precision``). A format-1 file is read with descriptor 1,
#: formats 1 and 2 without the dome statistic (a model without it is written as format 2).
FORMAT = 3
FORMATS = (1, 2, 3)
#: The statistics of :func:`frame_ood_parts`, in column order (a model without the dome
#: statistic has the first three: :attr:`FrameOODModel.part_names`).
PARTS = ("grid mahalanobis", "grid residual", "descriptor", "dome")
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
    dome : bool, fit and apply the ``dome`` statistic (:data:`DOME_FEATURES`; False: the format-2
        gate's three statistics)
    dome_shrinkage : float in [0, 1), weight of the identity in the dome values' correlation matrix
    """

    rows: int = 24
    cols: int = 32
    depth_scale: float = 10.0
    components: int = 24
    shrinkage: float = 0.1
    stride: int = 2
    quantile: float = 0.998
    descriptor: int = 2
    dome: bool = True
    dome_shrinkage: float = 0.3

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
        if not 0.0 <= self.dome_shrinkage < 1.0:
            raise ValueError(f"dome_shrinkage: expected in [0, 1), got {self.dome_shrinkage}")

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
    refs : array, shape (P,), medians of the :attr:`part_names` statistics over the fitting frames
        (P = 4 with the dome statistic, else 3)
    threshold : float or None, score above which a frame is refused (None until :func:`calibrate`)
    n_fit, n_val : int, frames used to fit and to calibrate
    dome_index : array of int, shape (m,), or None: the dome statistic's descriptor values
        (:func:`dome_index`); None without it (format 1 and 2 files)
    dome_mean, dome_scale : arrays, shape (m,); dome_precision : array, shape (m, m): its Gaussian
        (mean, floored sd, inverse of the shrunk correlation matrix)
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
    dome_index: np.ndarray | None = None
    dome_mean: np.ndarray | None = None
    dome_scale: np.ndarray | None = None
    dome_precision: np.ndarray | None = None

    _ARRAYS = ("mean", "basis", "variances", "desc_mean", "desc_scale", "desc_precision", "refs")
    _DOME = ("dome_mean", "dome_scale", "dome_precision")

    @property
    def has_dome(self) -> bool:
        return self.dome_index is not None

    @property
    def part_names(self) -> tuple[str, ...]:
        """The names of :func:`frame_ood_parts`' columns (:data:`PARTS`, without ``dome`` when absent)."""
        return PARTS if self.has_dome else PARTS[:3]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The model as named arrays (for an ``.npz``); :meth:`from_arrays` inverts it. Format
        :data:`FORMAT` with the dome statistic, 2 (the same arrays as before it) without."""
        c = self.config
        out = {k: np.asarray(getattr(self, k), np.float64) for k in self._ARRAYS}
        if self.has_dome:
            out.update({k: np.asarray(getattr(self, k), np.float64) for k in self._DOME})
            out["dome_index"] = np.asarray(self.dome_index, np.int64)
            out["dome_shrinkage"] = np.array(c.dome_shrinkage, np.float64)
        out.update({
            "format": np.array(FORMAT if self.has_dome else 2, np.int64),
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
        dome_missing = [k for k in ("dome_index", "dome_shrinkage", *cls._DOME) if k not in arrays] if fmt >= 3 else []
        if dome_missing:
            raise ValueError(f"frame OOD statistics: missing {', '.join(dome_missing)}")
        version = int(np.asarray(arrays["descriptor"])) if fmt >= 2 else 1
        rows, cols, stride = (int(v) for v in as_array("grid", arrays["grid"], shape=(3,)))
        depth_scale, shrinkage, quantile = (float(v) for v in as_array("scalars", arrays["scalars"], shape=(3,)))
        basis = as_array("basis", arrays["basis"], ndim=2)
        dome = fmt >= 3
        cfg = FrameOODConfig(rows=rows, cols=cols, depth_scale=depth_scale, components=int(basis.shape[0]),
                             shrinkage=shrinkage, stride=stride, quantile=quantile, descriptor=version, dome=dome,
                             dome_shrinkage=(float(np.asarray(arrays["dome_shrinkage"])) if dome
                                             else FrameOODConfig.dome_shrinkage))
        g, n = cfg.n_grid, N_DESCRIPTOR
        vals = {
            "mean": as_array("mean", arrays["mean"], shape=(g,)),
            "basis": as_array("basis", basis, shape=(cfg.components, g)),
            "variances": as_array("variances", arrays["variances"], shape=(cfg.components,)),
            "desc_mean": as_array("desc_mean", arrays["desc_mean"], shape=(n,)),
            "desc_scale": as_array("desc_scale", arrays["desc_scale"], shape=(n,)),
            "desc_precision": as_array("desc_precision", arrays["desc_precision"], shape=(n, n)),
            "refs": as_array("refs", arrays["refs"], shape=(4 if dome else 3,)),
        }
        if dome:
            idx = np.asarray(arrays["dome_index"])
            if idx.ndim != 1 or len(idx) < 1 or idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= n \
                    or len(unique_sorted(idx)) != len(idx):
                raise ValueError(f"frame OOD statistics: dome_index must be distinct descriptor indices in [0, {n})")
            m = len(idx)
            vals.update({"dome_index": idx.astype(np.int64),
                         "dome_mean": as_array("dome_mean", arrays["dome_mean"], shape=(m,)),
                         "dome_scale": as_array("dome_scale", arrays["dome_scale"], shape=(m,)),
                         "dome_precision": as_array("dome_precision", arrays["dome_precision"], shape=(m, m))})
            if np.any(vals["dome_scale"] <= 0):
                raise ValueError("frame OOD statistics: variances, scales and references must be > 0")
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
    col, d = subsample(rgb, depth, config.stride)
    ht = table_heights(d, stride=2)
    r, c = config.rows, config.cols
    colour, _ = block_mean(col, np.ones(d.shape, bool), r, c)
    ok = np.isfinite(ht)
    hm, counts = block_mean(np.where(ok, ht, 0.0)[..., None], ok, r, c)
    height = config.depth_scale * np.where(counts > 0, hm[..., 0], 0.0)
    desc = descriptor_of(col, ht, config.descriptor)
    return np.concatenate([colour.ravel(), height.ravel(), desc])


def _check_features(features: np.ndarray, n_features: int) -> np.ndarray:
    x = as_array("features", features, ndim=2)
    if x.shape[1] != n_features:
        raise ValueError(f"features: expected (n, {n_features}), got {x.shape}")
    return x


def frame_ood_parts(model: FrameOODModel, features: np.ndarray) -> np.ndarray:
    """The raw statistics (:attr:`FrameOODModel.part_names`) of each frame.

    Parameters
    ----------
    features : array, shape (n, D) (:func:`frame_features` rows)

    Returns
    -------
    parts : array, shape (n, P): grid Mahalanobis / K, grid residual, descriptor Mahalanobis / N,
        and with the dome statistic (P = 4) the dome values' Mahalanobis / m
    """
    x = _check_features(features, model.config.n_features)
    g = x[:, : model.config.n_grid] - model.mean
    z = g @ model.basis.T
    maha = np.sum(z ** 2 / model.variances, axis=1) / len(model.variances)
    resid = np.maximum(np.sum(g ** 2, axis=1) - np.sum(z ** 2, axis=1), 0.0)
    u = (x[:, model.config.n_grid:] - model.desc_mean) / model.desc_scale
    desc = np.einsum("ij,jk,ik->i", u, model.desc_precision, u) / len(model.desc_mean)
    if not model.has_dome:
        return np.stack([maha, resid, desc], axis=1)
    w = (x[:, model.config.n_grid:][:, model.dome_index] - model.dome_mean) / model.dome_scale
    dome = np.einsum("ij,jk,ik->i", w, model.dome_precision, w) / len(model.dome_index)
    return np.stack([maha, resid, desc, dome], axis=1)


def frame_ood_scores(model: FrameOODModel, features: np.ndarray) -> np.ndarray:
    """Score of each frame: the largest of its statistics (:attr:`FrameOODModel.part_names`) over
    their training medians.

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
    prec = _shrunk_precision((dx - dmean) / dscale, config.shrinkage)
    dome: dict = {}
    if config.dome:
        idx = dome_index()
        dome = {"dome_index": idx, "dome_mean": dmean[idx].copy(), "dome_scale": dscale[idx].copy(),
                "dome_precision": _shrunk_precision((dx[:, idx] - dmean[idx]) / dscale[idx], config.dome_shrinkage)}
    model = FrameOODModel(config, mean, vt[:k].copy(), var, dmean, dscale, prec, np.ones(4 if config.dome else 3), None,
                          n, 0, **dome)
    refs = np.maximum(np.median(frame_ood_parts(model, x), axis=0), 1e-12)
    return replace(model, refs=refs)


def _shrunk_precision(u: np.ndarray, shrinkage: float) -> np.ndarray:
    """Inverse of the correlation matrix of standardised rows ``u`` (n, m), shrunk towards the identity."""
    corr = (u.T @ u) / (len(u) - 1)
    return np.linalg.inv((1.0 - shrinkage) * corr + shrinkage * np.eye(len(corr)))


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
