"""The zoo manifest's JSON decoder (io/zoo.json_loads, msgspec with json's fallback) gives what
``json.loads`` gives: the same objects and floats bit for bit, or the same refusal."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmp_edge.io.zoo import ZOO_DIR, json_loads


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return np.float64(a).view(np.uint64) == np.float64(b).view(np.uint64)  # -0.0, NaN payloads too
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_the_committed_manifest_decodes_as_json_does():
    data = (ZOO_DIR / "manifest.json").read_bytes()
    assert _same(json_loads(data), json.loads(data))


def test_floats_are_the_correctly_rounded_ones():
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**63, 60000, dtype=np.uint64) | (rng.integers(0, 2, 60000, dtype=np.uint64) << np.uint64(63))
    x = bits.view(np.float64)
    vals = [float(v) for v in x[np.isfinite(x)]] + [float(v) for v in rng.normal(size=20000)]
    vals += [5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -0.0, 0.1, 1 / 3]
    texts = [json.dumps(vals), "[" + ",".join(f"{v:.6g}" for v in vals) + "]",
             "[" + ",".join(f"{v:.25e}" for v in vals[:20000]) + "]"]
    for text in texts:
        assert _same(json_loads(text.encode()), json.loads(text))


@pytest.mark.parametrize("text", [
    b'{"a": 1, "a": 2}', b'123456789012345678901234567890', b'-9223372036854775809', b'[1e400, -1e400]',
    b'[NaN, Infinity, -Infinity]', b'"\\ud800"', b'\xef\xbb\xbf{"a": [1]}', '{"a": "b"}'.encode("utf-16"),
    b' {"k": [true, false, null, "\\u00e9"]} ', b'{"nested": {"x": [[], {}]}}',
])
def test_edge_cases_decode_as_json_does(text):
    assert _same(json_loads(text), json.loads(text))


@pytest.mark.parametrize("text", [b"", b"{", b'{"a": }', b"[1, 2", b"nul", b'{"a": 1} x', b"\xff\xfe\x00"])
def test_what_json_refuses_is_refused_the_same_way(text):
    with pytest.raises(ValueError) as want:
        json.loads(text)
    with pytest.raises(ValueError) as got:
        json_loads(text)
    assert type(got.value) is type(want.value) and str(got.value) == str(want.value)
