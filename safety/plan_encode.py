"""Bulk encoding of a plan file's points: the bytes ``json.dumps`` writes, several times faster.

A plan file is compact JSON (``json.dumps(d, allow_nan=False, separators=(",", ":"))``); its
1 kHz points are nearly all of it (a reach: 3,600 points of 21 numbers; an exam 66,000), and
``json`` spends ~1 us on each number's ``repr`` (a reach's file took 60-110 ms to encode, a
noticeable part of a cold ``deepmp-edge plan``). Here msgspec encodes the points and ``json``
the rest of the document, and the two are joined where the points belong.

The result is byte for byte what ``json.dumps`` writes (tests/safety/test_plan_encode.py):

- msgspec writes a float as its shortest round-trip digits, as ``repr`` does, and for
  1e-4 <= |x| < 1e16 (and 0) in the same notation; outside that range ``repr`` writes an
  exponent (``1e-05``, ``1e+16``) where msgspec writes ``1e-5``, ``0.00001`` or ``1e16``: those
  numbers (a reach has a few hundred, accelerations near rest) go in as ``msgspec.Raw`` of
  their ``repr``, the token ``json`` writes;
- the points are taken only when every point is a plain ``dict`` with the five keys
  ``plan_to_dict`` writes, in its order, the three joint lists plain ``list`` s of plain
  ``float``, ``effort`` an empty list and ``time_from_start`` ``{"sec": int, "nanosec": int}``
  with ints msgspec takes (so no type reaches msgspec that it writes otherwise than ``json``,
  or writes where ``json`` refuses); a NaN or infinity (``json`` refuses them) or anything else
  sends the document whole to ``json.dumps``, with its result or its error.

A writer that has the trajectory as arrays (``plan_io.plan_bytes``) skips the dicts altogether:
:func:`points_json` writes the points' text straight from the arrays (msgspec writes the
numbers of all points in one call, a separator between each point's three joint lists; the text
is cut at the separators and joined with the keys) and :func:`document_json` puts it where the
points belong in the rest of the document, which ``json`` writes.
"""

from __future__ import annotations

import json
from itertools import chain

import numpy as np

from deepmp_edge.safety.plan_fast import gc_paused

try:  # a dependency of the package; without it plan files are encoded by json alone (slower)
    import msgspec
except ImportError:  # pragma: no cover - exercised by monkeypatching in the tests
    msgspec = None

__all__ = ["plan_json_bytes", "points_json", "document_json", "POINT_KEYS"]

#: The keys of a trajectory point, in the order ``plan_to_dict`` writes them.
POINT_KEYS = ("positions", "velocities", "accelerations", "effort", "time_from_start")
_JOINT_KEYS = POINT_KEYS[:3]
_TIME_KEYS = ("sec", "nanosec")
#: Stands in for the points while ``json`` encodes the rest (a string no plan contains: ``json``
#: writes its NUL characters escaped, and the document is taken only if it occurs once).
_MARK = "\x00deepmp-edge points\x00"


#: Stands between the joint lists in the flat array msgspec writes: no plan value can equal it
#: (values of 1e16 or more take json's path), and msgspec writes it ``1e300``.
_SEP = 1e300
_SEP_TEXT = b",1e300,"
_POINT_TEXT = (b'],"velocities":[', b'],"accelerations":[', b'],"effort":[],"time_from_start":{"sec":',
               b',"nanosec":')


def _json(d: object) -> bytes:
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def _plain_points(pts: list) -> list | None:
    """The joint lists of the points in order (positions, velocities, accelerations of each) when
    every point has exactly the types :func:`plan_json_bytes` may give msgspec, else None."""
    for p in pts:
        if type(p) is not dict or tuple(p) != POINT_KEYS:
            return None
        e, tf = p["effort"], p["time_from_start"]
        if type(e) is not list or e or type(tf) is not dict or tuple(tf) != _TIME_KEYS:
            return None
        if type(tf["sec"]) is not int or type(tf["nanosec"]) is not int:
            return None
    rows = [p[k] for p in pts for k in _JOINT_KEYS]
    return rows if set(map(type, rows)) <= {list} else None


def _other_notation(pts: list, rows: list) -> list | None:
    """``pts`` with every float that msgspec writes in another notation than ``repr`` (0 <
    |x| < 1e-4 or |x| >= 1e16) as ``msgspec.Raw(repr(x))`` (copies of the points and lists
    concerned; ``pts`` itself is not changed), or None when a value is not a plain float or not
    finite."""
    flat = list(chain.from_iterable(rows))
    if not set(map(type, flat)) <= {float}:
        return None
    x = np.abs(np.array(flat, dtype=np.float64))
    if not np.isfinite(x).all():
        return None
    other = np.flatnonzero(((x < 1e-4) & (x > 0)) | (x >= 1e16))
    if not len(other):
        return pts
    ends = np.cumsum([len(r) for r in rows])
    row_of = np.searchsorted(ends, other, side="right")
    out, copies = list(pts), {}
    for i, r in zip(other.tolist(), row_of.tolist()):
        if r not in copies:
            copies[r] = list(rows[r])
            k, key = divmod(r, 3)
            out[k] = {**out[k], _JOINT_KEYS[key]: copies[r]}
        copies[r][i - (int(ends[r - 1]) if r else 0)] = msgspec.Raw(repr(flat[i]).encode())
    return out


def plan_json_bytes(d: dict) -> bytes:
    """``json.dumps(d, allow_nan=False, separators=(",", ":")).encode()``, the points (``d``'s
    ``trajectory.points``) encoded in bulk where they are the plain points the module names.

    The cyclic garbage collector is paused meanwhile: the copies and ``Raw`` tokens made here
    set off its full passes over the document's ~10^5 containers (a third of the time on an
    exam; nothing made here is cyclic)."""
    with gc_paused():
        return _plan_json_bytes(d)


def _plan_json_bytes(d: dict) -> bytes:
    traj = d.get("trajectory") if type(d) is dict else None
    pts = traj.get("points") if type(traj) is dict else None
    rows = _plain_points(pts) if msgspec is not None and type(pts) is list else None
    enc = None if rows is None else _other_notation(pts, rows)
    if enc is None:
        return _json(d)
    try:
        body = msgspec.json.encode(enc)
    except (TypeError, ValueError, OverflowError, msgspec.EncodeError):  # e.g. an int beyond 64 bits
        return _json(d)
    head = _json({**d, "trajectory": {**traj, "points": _MARK}})
    mark = json.dumps(_MARK).encode()
    if head.count(mark) != 1:
        return _json(d)
    return head.replace(mark, body)


def points_json(ns: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> bytes | None:
    """The text ``json`` writes for the points ``plan_to_dict`` builds from these arrays, or None.

    Parameters
    ----------
    ns : (K,) int64, time from start, ns (0 <= ns < 2**62)
    q, qd, qdd : (K, 7) float64, finite

    Returns None (the caller then writes the dicts with ``json``) without msgspec or where a
    value is 1e16 or more in magnitude. A joint list holding a value msgspec writes in another
    notation than ``repr`` (0 < |x| < 1e-4) is written by ``repr``, the token ``json`` writes.
    """
    k = len(ns)
    if msgspec is None or k == 0:
        return None
    a = np.empty((k, 3, 8))
    a[:, 0, :7], a[:, 1, :7], a[:, 2, :7], a[:, :, 7] = q, qd, qdd, _SEP
    rows = a.reshape(3 * k, 8)[:, :7]
    x = np.abs(rows)
    if not (x < 1e16).all():
        return None
    lists = msgspec.json.encode(a.ravel()[:-1].tolist())[1:-1].split(_SEP_TEXT)
    if len(lists) != 3 * k:  # pragma: no cover - the separator's text is msgspec's own
        return None
    for r in np.flatnonzero(((x < 1e-4) & (x > 0)).any(axis=1)).tolist():
        lists[r] = ",".join(map(repr, rows[r].tolist())).encode()
    sec = msgspec.json.encode((ns // 1_000_000_000).tolist())[1:-1].split(b",")
    nsec = msgspec.json.encode((ns % 1_000_000_000).tolist())[1:-1].split(b",")
    parts: list = [b'}},{"positions":['] * (10 * k)  # a point's ten pieces, then "}}]"
    parts[0] = b'[{"positions":['
    parts[1::10], parts[3::10], parts[5::10] = lists[0::3], lists[1::3], lists[2::3]
    parts[2::10], parts[4::10], parts[6::10], parts[8::10] = ([t] * k for t in _POINT_TEXT)
    parts[7::10], parts[9::10] = sec, nsec
    parts.append(b"}}]")
    return b"".join(parts)


def document_json(doc: dict, points: bytes) -> bytes | None:
    """``json`` 's bytes of ``doc`` with ``points`` (JSON text) as its ``trajectory.points``
    (last in ``trajectory`` where ``doc`` has none), or None where the stand-in text for the
    points is not found once. Errors of the rest of the document are ``json.dumps`` ' own."""
    traj = doc["trajectory"]
    head = _json({**doc, "trajectory": {**traj, "points": _MARK}})
    mark = json.dumps(_MARK).encode()
    if head.count(mark) != 1:
        return None
    return head.replace(mark, points)
