"""The bulk plan reader (``read_plan_arrays``, :mod:`deepmp_edge.safety.plan_fast`) against the
reference reader (``read_plan``: ``json.loads`` + ``validate_plan_dict``).

Both must accept the same files with bit-identical arrays and documents, and refuse the same
files with the same message; the bulk decoder must really take the files ``plan`` writes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepmp_edge.core.joints import JOINT_NAMES
from deepmp_edge.safety import plan_fast
from deepmp_edge.safety.plan_io import PlanFormatError, plan_arrays, plan_json, read_plan, read_plan_arrays
from deepmp_edge.safety.plan_schema import FORMAT, FORMAT_VERSION, FRAME_ID

K = 40


def _doc(rng: np.random.Generator, task: str = "rtp") -> dict:
    """A plan document as ``plan_to_dict`` lays it out, K points of random shortest-repr floats."""
    q = rng.normal(0, 1, (K, 7))
    pts = []
    for k in range(K):
        ns = 1_000_000 * k + (7 if k == 3 else 0)
        pts.append({"positions": [float(x) for x in q[k]],
                    "velocities": [float(x) for x in rng.normal(0, 1e-3, 7)],
                    "accelerations": [float(x) for x in rng.normal(0, 1e3, 7)],
                    "effort": [], "time_from_start": {"sec": ns // 10**9, "nanosec": ns % 10**9}})
    meta = {"safety_report": {"task": task, "passed": True, "checks": [], "config": {"a": 1}}, "model": "m\u00e9"}
    if task == "exam":
        meta["segments"] = [{"start_index": 0, "end_index": 20, "safety_report": {"task": "rtp", "start_state": [0]}},
                            {"start_index": 20, "end_index": K - 1,
                             "safety_report": {"task": "wpp", "start_state": [0]}}]
    return {"format": FORMAT, "format_version": FORMAT_VERSION,
            "trajectory": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": FRAME_ID},
                           "joint_names": list(JOINT_NAMES), "points": pts},
            "metadata": meta, "timings": {"durations_ms": {"x": 1.5}}}


def _outcome(fn, path):
    try:
        return "ok", fn(path)
    except PlanFormatError as exc:
        return "refused", str(exc)


def _same_reading(path) -> str:
    """Read ``path`` with both readers; assert they agree; return 'ok' or 'refused'."""
    ref = _outcome(read_plan, path)
    new = _outcome(read_plan_arrays, path)
    assert ref[0] == new[0], (ref, new)
    if ref[0] == "refused":
        assert ref[1] == new[1]
        return "refused"
    d = ref[1]
    doc, arr = new[1]
    want = plan_arrays(d)
    for key in ("t", "q", "qd", "qdd"):
        a, b = np.asarray(getattr(want, key)), np.asarray(getattr(arr, key))
        assert a.shape == b.shape and a.dtype == b.dtype == np.float64
        assert np.array_equal(a.view(np.int64), b.view(np.int64)), key  # bit for bit (-0.0 too)
    assert doc == {**d, "trajectory": {k: v for k, v in d["trajectory"].items() if k != "points"}}
    assert list(doc) == list(d)
    return "ok"


def test_the_bulk_decoder_takes_the_files_plan_writes_bit_for_bit(tmp_path):
    for seed, task in ((0, "rtp"), (1, "exam")):
        p = tmp_path / f"{task}.json"
        p.write_bytes(plan_json(_doc(np.random.default_rng(seed), task)))
        assert plan_fast.decode_points_fast(p.read_bytes()) is not None  # not silently the slow path
        assert _same_reading(p) == "ok"


def test_float_tokens_decode_exactly_as_python_parses_them(tmp_path):
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**63, 7 * K, dtype=np.int64) | rng.integers(0, 2, 7 * K).astype(np.int64) << 63
    vals = bits.view(np.float64)
    vals = np.where(np.isfinite(vals), vals, 1.5).reshape(K, 7)  # every exponent, subnormals too
    d = _doc(rng)
    for k, pt in enumerate(d["trajectory"]["points"]):
        pt["positions"] = [float(x) for x in vals[k]]
    text = plan_json(d).decode()
    # long and halfway-case tokens that are no shortest repr (read by hand-made files)
    hard = ["2.2250738585072011e-308", "4.9406564584124654e-324", "9007199254740993", "0.1000000000000000055511151231257827",
            "1.00000000000000011102230246251565404236316680908203125", "123456789012345678901234567890", "-0", "1e-400",
            "7.2057594037927933e16"]
    first = text.index('"positions":[') + len('"positions":[')
    end = text.index("]", first)
    text = text[:first] + ",".join(hard[:7]) + text[end:]
    p = tmp_path / "floats.json"
    p.write_text(text)
    assert plan_fast.decode_points_fast(p.read_bytes()) is not None
    assert _same_reading(p) == "ok"
    _, arr = read_plan_arrays(p)
    assert [float(h) for h in hard[:7]] == arr.q[0].tolist()


def _set(path, value):
    def edit(d):
        *keys, last = path
        node = d
        for k in keys:
            node = node[k]
        node[last] = value
    return edit


def _pt(i, key, value):
    return _set(("trajectory", "points", i, key), value)


EDITS = {
    "int positions": _pt(2, "positions", [0, 1, -2, 3, 4, 5, 6]),
    "extra point key": _pt(4, "extra", {"a": [1, 2]}),
    "no effort": lambda d: d["trajectory"]["points"][5].pop("effort"),
    "effort given": _pt(5, "effort", [0.0] * 7),
    "effort null": _pt(5, "effort", None),
    "six positions": _pt(3, "positions", [0.0] * 6),
    "bool position": _pt(3, "velocities", [True] + [0.0] * 6),
    "string position": _pt(3, "accelerations", ["1"] + [0.0] * 6),
    "null position": _pt(3, "positions", [None] + [0.0] * 6),
    "nan position": _pt(3, "positions", [float("nan")] + [0.0] * 6),
    "inf velocity": _pt(6, "velocities", [float("inf")] + [0.0] * 6),
    "huge int": _pt(6, "positions", [10**400] + [0.0] * 6),
    "positions missing": lambda d: d["trajectory"]["points"][7].pop("positions"),
    "point not an object": _set(("trajectory", "points", 7), [1, 2]),
    "float sec": _pt(8, "time_from_start", {"sec": 0.0, "nanosec": 8_000_000}),
    "bool nanosec": _pt(8, "time_from_start", {"sec": 0, "nanosec": True}),
    "nanosec range": _pt(8, "time_from_start", {"sec": 0, "nanosec": 10**9}),
    "negative sec": _pt(0, "time_from_start", {"sec": -1, "nanosec": 0}),
    "times repeat": _pt(9, "time_from_start", {"sec": 0, "nanosec": 8_000_000}),
    "extra time key": _pt(9, "time_from_start", {"sec": 0, "nanosec": 9_000_000, "x": 1}),
    "big sec": _pt(K - 1, "time_from_start", {"sec": 2**62, "nanosec": 0}),
    "huge sec": _pt(K - 1, "time_from_start", {"sec": 10**30, "nanosec": 0}),
    "one point": lambda d: d["trajectory"].__setitem__("points", d["trajectory"]["points"][:1]),
    "points not a list": _set(("trajectory", "points"), {"a": 1}),
    "no points": lambda d: d["trajectory"].pop("points"),
    "bad frame": _set(("trajectory", "header", "frame_id"), "world"),
    "bad joint names": _set(("trajectory", "joint_names"), ["a"] * 7),
    "bad version": _set(("format_version",), 1),
    "trajectory not an object": _set(("trajectory",), [1]),
    "no report": lambda d: d["metadata"].pop("safety_report"),
    "bad task": _set(("metadata", "safety_report", "task"), "dance"),
    "nan in metadata": _set(("metadata", "x"), float("nan")),
    "exam without segments": _set(("metadata", "safety_report", "task"), "exam"),
}


@pytest.mark.parametrize("name", sorted(EDITS))
def test_an_edited_file_is_read_alike_by_both_readers(tmp_path, name):
    d = _doc(np.random.default_rng(3))
    EDITS[name](d)
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(d, separators=(",", ":")))  # NaN literals where an edit put one
    _same_reading(p)


@pytest.mark.parametrize("form", ["indented", "unicode", "bom", "duplicate points", "duplicate trajectory",
                                  "truncated", "trailing", "latin-1", "not json"])
def test_text_forms_are_read_alike_by_both_readers(tmp_path, form):
    d = _doc(np.random.default_rng(4))
    text = json.dumps(d, separators=(",", ":"))
    if form == "indented":
        data = json.dumps(d, indent=2).encode()
    elif form == "unicode":
        data = json.dumps(d, ensure_ascii=False).encode()
    elif form == "bom":
        data = b"\xef\xbb\xbf" + text.encode()
    elif form == "duplicate points":  # JSON keeps the last: a one-point list
        data = text.replace('"metadata":', '"metadata":', 1).replace(
            '},"metadata"', ',"points":[' + json.dumps(d["trajectory"]["points"][0]) + ']},"metadata"', 1).encode()
    elif form == "duplicate trajectory":
        data = (text[:-1] + ',"trajectory":' + json.dumps({**d["trajectory"], "points": d["trajectory"]["points"][:1]})
                + "}").encode()
    elif form == "truncated":
        data = text[: len(text) // 2].encode()
    elif form == "trailing":
        data = (text + " x").encode()
    elif form == "latin-1":
        data = text.replace('"model":"m\\u00e9"', '"model":"m\u00e9"').encode("latin-1")
    else:
        data = b"\x00\x01"
    p = tmp_path / "form.json"
    p.write_bytes(data)
    expect = {"indented": "ok", "unicode": "ok", "bom": "ok", "duplicate points": "refused",
              "duplicate trajectory": "refused", "truncated": "refused", "trailing": "refused", "latin-1": "refused",
              "not json": "refused"}
    assert _same_reading(p) == expect[form]


def test_without_msgspec_the_arrays_come_from_json(tmp_path, monkeypatch):
    p = tmp_path / "plan.json"
    p.write_bytes(plan_json(_doc(np.random.default_rng(5))))
    monkeypatch.setattr(plan_fast, "msgspec", None)
    assert plan_fast.decode_points_fast(p.read_bytes()) is None
    assert _same_reading(p) == "ok"
