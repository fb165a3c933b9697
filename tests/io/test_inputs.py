"""Planner input validation: every bad camera input is refused with a message naming it."""

import numpy as np
import pytest

from deepmp_edge.core.camera import D435I
from deepmp_edge.io.inputs import check_depth, check_image, read_depth, read_image
from deepmp_edge.core.validate import InputError


def good_depth():
    return np.full((480, 640), 0.5, dtype=np.float32)


def test_good_inputs_pass_and_uint16_millimetres_convert():
    img = np.zeros((480, 640, 4), dtype=np.uint8)
    assert check_image(img, D435I).shape == (480, 640, 3)
    d = check_depth((good_depth() * 1000).astype(np.uint16), D435I)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, 0.5)


@pytest.mark.parametrize(
    "img, match",
    [
        (np.zeros((480, 640, 3), dtype=np.float32), "8-bit"),
        (np.zeros((480, 640), dtype=np.uint8), "3-channel"),
        (np.zeros((240, 320, 3), dtype=np.uint8), "640x480"),
    ],
)
def test_bad_images_are_refused(img, match):
    with pytest.raises(InputError, match=match):
        check_image(img, D435I)


def nan_depth():
    d = good_depth()
    d[10, 10] = np.nan
    return d


def mostly_invalid():
    d = np.zeros((480, 640), dtype=np.float32)
    d[:10] = 0.5
    return d


@pytest.mark.parametrize(
    "depth, match",
    [
        (np.full((480, 640), np.nan, dtype=np.float32), "valid"),
        (np.full((480, 640), 500.0, dtype=np.float32), r"millimetres stored as float"),
        (mostly_invalid(), "valid"),
        (np.zeros((480, 639), dtype=np.float32) + 0.5, "shape"),
        (np.full((480, 640), 1, dtype=np.int64), "dtype"),
        (-good_depth(), "negative"),
    ],
)
def test_bad_depth_is_refused(depth, match):
    with pytest.raises(InputError, match=match):
        check_depth(depth, D435I)


def test_files_are_read_safely_and_errors_name_the_file(tmp_path):
    import cv2

    png = tmp_path / "img.png"
    cv2.imwrite(str(png), np.zeros((480, 640, 3), dtype=np.uint8))
    assert read_image(png, D435I).shape == (480, 640, 3)
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG not really")
    with pytest.raises(InputError, match="corrupt.png"):
        read_image(corrupt, D435I)
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "missing.png", D435I)
    pickled = tmp_path / "pickled.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled"):
        read_depth(pickled, D435I)
    truncated = tmp_path / "truncated.npy"
    np.save(truncated, good_depth())
    truncated.write_bytes(truncated.read_bytes()[:1000])
    with pytest.raises(InputError, match="truncated.npy"):
        read_depth(truncated, D435I)


def test_ros_depth_conventions_nan_and_inf_are_invalid_pixels_rep118():
    d = nan_depth()
    d[20, 20], d[30, 30] = np.inf, -np.inf
    out = check_depth(d, D435I)
    assert out[10, 10] == 0 and out[20, 20] == 0 and out[30, 30] == 0 and np.all(np.isfinite(out))
    assert np.count_nonzero(out == 0) == 3
    mm = (good_depth() * 1000).astype(np.uint16)
    mm[0, 0] = 0
    np.testing.assert_allclose(check_depth(mm, D435I)[0, :2], [0.0, 0.5])


def test_bgr8_arrays_are_reordered_and_unknown_encodings_refused():
    img = np.zeros((480, 640, 3), dtype=np.uint8)
    img[..., 0] = 200  # red in RGB, blue in BGR
    assert check_image(img, D435I)[0, 0].tolist() == [200, 0, 0]
    assert check_image(img, D435I, encoding="bgr8")[0, 0].tolist() == [0, 0, 200]
    with pytest.raises(InputError, match="encoding"):
        check_image(img, D435I, encoding="mono8")


def test_npy_header_is_bounded_before_loading(tmp_path):
    from numpy.lib import format as npf

    huge = tmp_path / "huge.npy"
    with open(huge, "wb") as fh:  # a header claiming 100000 x 100000 float32 (40 GB), no data
        npf.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000)})
    with pytest.raises(InputError, match="huge.npy"):
        read_depth(huge, D435I)
    big = tmp_path / "big.npy"
    with open(big, "wb") as fh:  # the right shape, but far too short for it
        npf.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (480, 640)})
        fh.write(b"\0" * 100)
    with pytest.raises(InputError, match="truncated"):
        read_depth(big, D435I)


def test_image_size_is_read_from_the_header_before_decoding(tmp_path, monkeypatch):
    import struct
    import zlib

    import cv2

    from deepmp_edge.io.files import image_header

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    bomb = tmp_path / "bomb.png"  # 25000 x 25000 RGB header with a tiny (invalid) body
    bomb.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 25000, 25000, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b""))
    assert image_header(bomb)[1:3] == (25000, 25000)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded before the size check"))
    with pytest.raises(InputError, match="25000x25000"):
        read_image(bomb, D435I)
    jpg = tmp_path / "small.jpg"
    monkeypatch.undo()
    cv2.imwrite(str(jpg), np.zeros((240, 320, 3), dtype=np.uint8))
    assert image_header(jpg) == ("jpeg", 320, 240, 3)
    with pytest.raises(InputError, match="640x480"):
        read_image(jpg, D435I)
