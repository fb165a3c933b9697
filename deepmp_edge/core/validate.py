"""Validation at the boundary: arrays checked once, with messages that name the culprit.

Every function raises :class:`ValueError` with a one-line message naming the argument, what was
expected and what was found. Files are read (and checked) in :mod:`deepmp_edge.io.files`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


from deepmp_edge.core.errors import InputError


def as_array(
    name: str,
    value: object,
    shape: Sequence[int | None] | None = None,
    *,
    ndim: int | Sequence[int] | None = None,
    finite: bool = True,
    dtype: type = np.float64,
) -> np.ndarray:
    """Return ``value`` as an array of ``dtype`` after checking its shape and finiteness.

    Parameters
    ----------
    name : str
        Argument name used in the error message.
    value : array_like
        The value to check. Object, string and complex arrays are rejected.
    shape : sequence of int or None, optional
        Expected shape; ``None`` entries match any size.
    ndim : int or sequence of int, optional
        Allowed numbers of dimensions (when ``shape`` is not given).
    finite : bool
        Reject NaN and infinities.
    dtype : numpy dtype
        Output dtype.

    Returns
    -------
    array : ndarray, the checked array (a copy only when a conversion was needed).
    """
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise ValueError(f"{name}: expected {' or '.join(map(str, allowed))}-D array, got shape {arr.shape}")
    arr = arr.astype(dtype, copy=False)
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name}: contains {bad} NaN or infinite value(s)")
    return arr
