"""The WPP target encodings of the one shared preprocessing, and their record in model cards."""

from __future__ import annotations

import numpy as np
import pytest

from deepmp_edge.core.preprocess import (
    DEFAULT_TARGET_ENCODING,
    IMAGE_SIZE,
    TARGET_ENCODINGS,
    target_encoding_of,
    target_tensor,
    target_width,
)


def test_default_encoding_is_the_old_pixel_input_so_old_cards_keep_working():
    uv = np.array([[12.0, 200.0], [128.0, 64.0]])
    np.testing.assert_array_equal(target_tensor(uv), (uv / IMAGE_SIZE).astype(np.float32))
    assert target_encoding_of({}) == DEFAULT_TARGET_ENCODING == "pixel"
    assert target_encoding_of({"target_encoding": {"name": "fourier", "width": 18}}) == "fourier"
    with pytest.raises(ValueError, match="encoding"):
        target_encoding_of({"target_encoding": {"name": "raw-mm"}})


@pytest.mark.parametrize("encoding", sorted(TARGET_ENCODINGS))
def test_every_encoding_has_its_stated_width_and_is_finite(encoding):
    uv = np.random.default_rng(0).uniform(0, 255, (5, 2))
    x = target_tensor(uv, encoding, nipple_uv=np.array([128.0, 120.0]))
    assert x.shape == (5, target_width(encoding)) and x.dtype == np.float32 and np.all(np.isfinite(x))


def test_nipple_polar_needs_the_nipple_and_is_invariant_to_where_the_phantom_lies():
    with pytest.raises(ValueError, match="nipple"):
        target_tensor([100.0, 100.0], "nipple-polar")
    a = target_tensor([[150.0, 110.0]], "nipple-polar", [[120.0, 100.0]])
    b = target_tensor([[90.0, 60.0]], "nipple-polar", [[60.0, 50.0]])  # same offset, phantom moved
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_a_linear_read_out_recovers_the_wedge_direction_only_from_the_relative_encoding():
    """Wedge targets around nipples scattered over the image: the path direction (cos, sin) is
    a linear function of the nipple-polar features, but not of the raw pixel."""
    rng = np.random.default_rng(1)
    n = 400
    nip = rng.uniform(70, 190, (n, 2))
    th = rng.uniform(0, 2 * np.pi, n)
    uv = nip + rng.uniform(30, 50, n)[:, None] * np.column_stack([np.cos(th), np.sin(th)])
    y = np.column_stack([np.cos(th), np.sin(th)])

    def r2(x: np.ndarray) -> float:
        a = np.column_stack([x, np.ones(n)])
        coef, *_ = np.linalg.lstsq(a, y, rcond=None)
        return 1.0 - float(((a @ coef - y) ** 2).sum() / ((y - y.mean(axis=0)) ** 2).sum())

    assert r2(target_tensor(uv, "nipple-polar", nip)) > 0.99
    assert r2(target_tensor(uv, "pixel")) < 0.5


def test_a_head_takes_the_encoded_width():
    torch = pytest.importorskip("torch")
    from deepmp_edge.export.models import build_head

    head = build_head("cnn_residual", "wpp", 70, np.zeros(70), target_dim=target_width("fourier"))
    head.eval()
    z = torch.zeros(2, 3, 32, 32)  # the autoencoder's bottleneck
    out = head(z, torch.as_tensor(target_tensor([[10.0, 20.0], [30.0, 40.0]], "fourier")))
    assert out.shape == (2, 70)
    assert head.dense[0].in_features == 64 + 18
