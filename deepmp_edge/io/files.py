"""File reading and writing in one place: arrays and images read safely, text and JSON written atomically.

``core`` does no I/O; everything that touches the file system for the runtime goes through here.
Every reader raises :class:`~deepmp_edge.core.errors.InputError` with a one-line message naming
the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core.validate import InputError
from deepmp_edge.io.outputs import Staged

__all__ = [
    "load_npy",
    "load_image",
    "npy_header",
    "image_header",
    "MAX_NPY_BYTES",
    "MAX_IMAGE_PIXELS",
    "jsonable",
    "write_text",
    "write_json",
]


#: Largest ``.npy`` payload read at all, bytes (a 480x640 float64 depth is 2.4 MB); the header
#: is read and bounded first, so a file claiming a huge shape never reaches an allocation.
MAX_NPY_BYTES = 64 * 2**20
#: Largest image read at all, pixels (from the PNG/JPEG header, before decoding).
MAX_IMAGE_PIXELS = 16 * 2**20


def npy_header(path: str | Path, *, what: str = "array") -> tuple[tuple[int, ...], np.dtype, bool]:
    """The ``(shape, dtype, fortran_order)`` of a ``.npy`` file from its header alone.

    Refuses object/pickled dtypes and a header whose payload the file cannot hold (truncated).
    """
    from numpy.lib import format as npf

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p}")
    try:
        with open(p, "rb") as fh:
            version = npf.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = npf.read_array_header_1_0(fh, max_header_size=10_000)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = npf.read_array_header_2_0(fh, max_header_size=10_000)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            offset = fh.tell()
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise InputError(f"{p}: not a valid .npy file ({' '.join(str(exc).split())})") from None
    if dtype.hasobject:
        raise InputError(f"{p}: pickled/object arrays are refused (allow_pickle=False)")
    n = 1
    for s in shape:
        n *= int(s)
    if p.stat().st_size - offset < n * dtype.itemsize:
        raise InputError(f"{p}: truncated .npy file (header says {shape} {dtype}, file too short)")
    return tuple(int(s) for s in shape), dtype, bool(fortran)


def load_npy(
    path: str | Path,
    *,
    what: str = "array",
    shape: tuple[int, ...] | None = None,
    max_bytes: int = MAX_NPY_BYTES,
) -> np.ndarray:
    """Load a ``.npy`` file without ever unpickling, its header bounded first; errors name the file.

    Parameters
    ----------
    shape : expected shape, checked on the header before any data is read (optional)
    max_bytes : largest payload accepted (checked on the header)

    Returns
    -------
    array : ndarray, as stored (dtype unchecked here).
    """
    p = Path(path)
    hshape, dtype, _ = npy_header(p, what=what)
    if shape is not None and hshape != tuple(shape):
        raise InputError(f"{p}: expected {what} shape {tuple(shape)}, got {hshape} (from the .npy header)")
    nbytes = int(np.prod(hshape, dtype=np.float64)) * dtype.itemsize
    if nbytes > max_bytes:
        raise InputError(f"{p}: {what} of shape {hshape} {dtype} is {nbytes / 2**20:.0f} MiB, over the "
                         f"{max_bytes / 2**20:.0f} MiB bound")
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


def image_header(path: str | Path, *, what: str = "image") -> tuple[str, int, int, int | None]:
    """``(format, width, height, channels or None)`` of a PNG or JPEG file from its header.

    Read from the first bytes only (PNG IHDR; JPEG SOFn marker), never decoding pixels.
    Raises :class:`InputError` for anything else ("not a readable image").
    """
    import struct

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {p}")
    with open(p, "rb") as fh:
        head = fh.read(33)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 33 and head[12:16] == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
            if depth != 8 and colour != 3:
                raise InputError(f"{p}: expected an 8-bit image, got {depth}-bit PNG")
            channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(colour)
            return "png", int(w), int(h), channels
        if head[:2] == b"\xff\xd8":
            fh.seek(2)
            for _ in range(10_000):
                marker = fh.read(2)
                if len(marker) < 2 or marker[0] != 0xFF:
                    break
                if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
                    continue
                seg = fh.read(2)
                if len(seg) < 2:
                    break
                length = struct.unpack(">H", seg)[0]
                if marker[1] in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                    sof = fh.read(6)
                    if len(sof) < 6:
                        break
                    prec, h, w, nc = struct.unpack(">BHHB", sof)
                    if prec != 8:
                        raise InputError(f"{p}: expected an 8-bit image, got {prec}-bit JPEG")
                    return "jpeg", int(w), int(h), int(nc)
                fh.seek(length - 2, 1)
    raise InputError(f"{p}: not a readable image (expected PNG or JPEG)")


def load_image(
    path: str | Path,
    *,
    what: str = "image",
    size: tuple[int, int] | None = None,
    max_pixels: int = MAX_IMAGE_PIXELS,
) -> np.ndarray:
    """Read a colour PNG/JPEG file as RGB uint8, shape (H, W, 3); errors name the file.

    The header is checked first (:func:`image_header`): format, bit depth, channel count, the
    expected ``size`` ``(width, height)`` when given, and at most ``max_pixels``; only then are
    the pixels decoded.
    """
    import cv2

    p = Path(path)
    _, w, h, channels = image_header(p, what=what)
    if channels is not None and channels not in (3, 4):
        raise InputError(f"{p}: expected a 3-channel colour image, got {channels} channel(s)")
    if size is not None and (w, h) != tuple(size):
        raise InputError(f"{p}: expected {size[0]}x{size[1]} (the camera's resolution), got {w}x{h}")
    if w * h > max_pixels:
        raise InputError(f"{p}: {w}x{h} is over the {max_pixels} pixel bound")
    raw = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if img is None:
        raise InputError(f"{p}: not a readable image")
    if img.dtype != np.uint8:
        raise InputError(f"{p}: expected an 8-bit image, got {img.dtype}")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        got = 1 if img.ndim == 2 else img.shape[2]
        raise InputError(f"{p}: expected a 3-channel colour image, got {got} channel(s)")
    if img.shape[:2] != (h, w):
        raise InputError(f"{p}: decoded size {img.shape[1]}x{img.shape[0]} differs from its header {w}x{h}")
    return np.ascontiguousarray(img[:, :, 2::-1])  # BGR(A) -> RGB


def jsonable(value: object, *, nonfinite_as_null: bool = False) -> object:
    """``value`` with numpy arrays and scalars as plain lists and numbers (dict keys as str).

    ``nonfinite_as_null`` writes NaN and infinities as ``None`` (JSON null) and paths as strings,
    for result tables; otherwise they are kept, so ``json.dumps(..., allow_nan=False)`` refuses them.
    """
    if isinstance(value, dict):
        return {str(k): jsonable(x, nonfinite_as_null=nonfinite_as_null) for k, x in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(x, nonfinite_as_null=nonfinite_as_null) for x in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), nonfinite_as_null=nonfinite_as_null)
    if isinstance(value, np.generic):
        return jsonable(value.item(), nonfinite_as_null=nonfinite_as_null)
    if nonfinite_as_null and isinstance(value, float) and not np.isfinite(value):
        return None
    if nonfinite_as_null and isinstance(value, Path):
        return str(value)
    return value


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (a temporary file beside it, fsynced, then renamed; 0644).

    The parent folder must exist; on any failure ``path`` is left as it was.
    """
    p = Path(path)
    with Staged() as staged:
        staged.write_bytes(p, text.encode())
        staged.commit()
    return p


def write_json(path: str | Path, obj: object, *, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON (``indent``, a final newline, no NaN) atomically; see :func:`write_text`."""
    import json

    return write_text(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")
