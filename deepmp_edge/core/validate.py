"""Validation at the boundary: arrays and files checked once, with messages that name the culprit.

Every function raises :class:`ValueError` (or :class:`InputError`, its subclass for files) with a
one-line message naming the argument or file, what was expected and what was found.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


class InputError(ValueError):
    """A file or argument handed to deepmp-edge is missing, corrupt or of the wrong kind."""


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


def load_npy(path: str | Path, *, what: str = "array") -> np.ndarray:
    """Load a ``.npy`` file without ever unpickling; errors name the file.

    Returns
    -------
    array : ndarray, exactly as stored (dtype and shape unchecked here).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p}")
    try:
        arr = np.load(p, allow_pickle=False)
    except ValueError as exc:  # numpy says "Object arrays cannot be loaded when allow_pickle=False"
        if "pickle" in str(exc):
            raise InputError(f"{p}: pickled/object arrays are refused (allow_pickle=False)") from None
        raise InputError(f"{p}: not a valid .npy file ({exc})") from None
    except (OSError, EOFError) as exc:
        raise InputError(f"{p}: not a valid .npy file ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise InputError(f"{p}: expected a single .npy array, got an archive")
    return arr


def load_image(path: str | Path, *, what: str = "image") -> np.ndarray:
    """Read a colour image file as RGB uint8, shape (H, W, 3); errors name the file."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p}")
    raw = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if img is None:
        raise InputError(f"{p}: not a readable image")
    if img.dtype != np.uint8:
        raise InputError(f"{p}: expected an 8-bit image, got {img.dtype}")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        got = 1 if img.ndim == 2 else img.shape[2]
        raise InputError(f"{p}: expected a 3-channel colour image, got {got} channel(s)")
    return np.ascontiguousarray(img[:, :, 2::-1])  # BGR(A) -> RGB
