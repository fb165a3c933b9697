"""The bulk plan writer (safety/plan_encode.plan_json_bytes, behind plan_io.plan_json) writes
the bytes ``json.dumps(d, allow_nan=False, separators=(",", ":"))`` writes, or refuses alike."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.safety import plan_encode
from deepmp_edge.safety.plan_encode import plan_json_bytes
from deepmp_edge.safety.plan_io import plan_json, plan_to_dict
from deepmp_edge.safety.plan_schema import FORMAT, FORMAT_VERSION, FRAME_ID


def _ref(d) -> bytes:
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def _values(rng: np.random.Generator, n: int) -> np.ndarray:
    """Floats of every magnitude and notation: random bit patterns, decades 1e-12..1e22 with
    1-17 significant digits, the neighbours of each power of ten, zeros and integers."""
    bits = rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64)
    bits = bits[np.isfinite(bits)]
    e = np.floor(rng.uniform(-12, 22, n))
    digits = rng.integers(1, 18, n)
    m = np.array([float(f"{v:.{int(k) - 1}e}") for v, k in zip(rng.uniform(1, 10, n), digits)])
    decades = m * 10.0**e * rng.choice([-1.0, 1.0], n)
    p10 = 10.0 ** np.arange(-12, 23)
    edges = np.concatenate([p10, np.nextafter(p10, 0), np.nextafter(p10, np.inf), [0.0, -0.0, 5e-324, 1.7976931348623157e308]])
    x = np.concatenate([bits, decades, edges, -edges, np.arange(-50, 50, dtype=float)])
    return rng.permutation(x)


def _doc(x: np.ndarray, meta: dict | None = None) -> dict:
    """A plan document laid out as plan_to_dict does, its 21 numbers per point taken from x."""
    x = x[: len(x) // 21 * 21].reshape(-1, 21)
    pts = [{"positions": [float(v) for v in r[:7]], "velocities": [float(v) for v in r[7:14]],
            "accelerations": [float(v) for v in r[14:]], "effort": [],
            "time_from_start": {"sec": k // 1000, "nanosec": (k % 1000) * 1_000_000}} for k, r in enumerate(x)]
    return {"format": FORMAT, "format_version": FORMAT_VERSION,
            "trajectory": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": FRAME_ID},
                           "joint_names": list(JOINT_NAMES), "points": pts},
            "metadata": meta if meta is not None else {"safety_report": {"passed": True, "value": 1e-7}, "model": "m\u00e9"}}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_bytes_are_json_dumps_bytes_for_floats_of_every_notation(seed):
    d = _doc(_values(np.random.default_rng(seed), 40000))
    before = copy.deepcopy(d)
    assert plan_json_bytes(d) == _ref(d)
    assert d == before  # the document is not changed (the Raw copies are the encoder's own)


def test_a_plan_to_dict_document_is_taken_by_the_bulk_path(monkeypatch):
    class Report:
        def to_dict(self):
            return {"passed": True, "checks": [{"name": "x", "value": 2.5e-05}], "durations_ms": {"x": 1.0}}

    class Plan:
        rng = np.random.default_rng(4)
        t = np.arange(500) * 1e-3
        q, qd = rng.normal(size=(500, 7)), rng.normal(size=(500, 7)) * 1e-3
        qdd = rng.normal(size=(500, 7)) * 10.0 ** rng.integers(-9, 3, (500, 7))
        report = Report()

    d = plan_to_dict(Plan(), {"task": "rtp"}, timings=True)
    assert d["trajectory"]["points"][0]["positions"] == [float(v) for v in Plan.q[0]]
    fallbacks = []
    real = plan_encode._json
    monkeypatch.setattr(plan_encode, "_json", lambda doc: fallbacks.append(doc is d) or real(doc))
    assert plan_json(d) == _ref(d)
    assert fallbacks == [False]  # json encoded only the head, never the whole document


def _point(d, k=3):
    return d["trajectory"]["points"][k]


CASES = {
    "nan": lambda d: _point(d)["velocities"].__setitem__(2, float("nan")),
    "inf": lambda d: _point(d)["positions"].__setitem__(0, float("inf")),
    "nan in metadata": lambda d: d["metadata"].__setitem__("x", float("nan")),
    "bool": lambda d: _point(d)["positions"].__setitem__(1, True),
    "int": lambda d: _point(d)["accelerations"].__setitem__(1, 3),
    "numpy float": lambda d: _point(d)["positions"].__setitem__(1, np.float64(0.25)),
    "numpy int": lambda d: _point(d)["positions"].__setitem__(1, np.int64(2)),
    "tuple": lambda d: _point(d).__setitem__("positions", tuple(_point(d)["positions"])),
    "a set": lambda d: _point(d).__setitem__("velocities", {1.0, 2.0}),
    "six joints": lambda d: _point(d)["positions"].pop(),
    "key order": lambda d: _point(d).__setitem__("positions", _point(d).pop("positions")),
    "extra key": lambda d: _point(d).__setitem__("extra", "\u00e9"),
    "effort": lambda d: _point(d).__setitem__("effort", [1.0]),
    "big sec": lambda d: _point(d)["time_from_start"].__setitem__("sec", 2**70),
    "bool sec": lambda d: _point(d)["time_from_start"].__setitem__("sec", False),
    "float sec": lambda d: _point(d)["time_from_start"].__setitem__("sec", 1.0),
    "point not a dict": lambda d: d["trajectory"]["points"].__setitem__(2, [1.0, 2.0]),
    "points not a list": lambda d: d["trajectory"].__setitem__("points", tuple(d["trajectory"]["points"])),
    "no points": lambda d: d["trajectory"].pop("points"),
    "marker in metadata": lambda d: d["metadata"].__setitem__("m", plan_encode._MARK),
    "unencodable metadata": lambda d: d["metadata"].__setitem__("o", object()),
    "non-ascii metadata": lambda d: d["metadata"].__setitem__("s", "\u00e9\u2603\x7f\x01"),
    "int keys in metadata": lambda d: d["metadata"].__setitem__("k", {1: 2, 2.5: 3, None: 4, True: 5}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_other_document_is_written_or_refused_as_json_does(case):
    d = _doc(_values(np.random.default_rng(9), 210))
    CASES[case](d)
    try:
        want = ("ok", _ref(d))
    except (TypeError, ValueError) as exc:
        want = ("error", type(exc), str(exc))
    try:
        got = ("ok", plan_json_bytes(d))
    except (TypeError, ValueError) as exc:
        got = ("error", type(exc), str(exc))
    assert got == want


def test_without_msgspec_json_writes_it(monkeypatch):
    monkeypatch.setattr(plan_encode, "msgspec", None)
    d = _doc(_values(np.random.default_rng(3), 2100))
    assert plan_json_bytes(d) == _ref(d)
