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
        (nan_depth(), "NaN"),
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
