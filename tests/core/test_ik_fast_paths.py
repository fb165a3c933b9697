"""The kinematics' per-call shortcuts change nothing: the input fast path checks what as_array
checks, and the pinocchio Data kept per thread (shared by inverse_kinematics and
forward_kinematics) carries no state from one call to the next (the same posture bit for bit,
whatever was solved before and on whichever thread)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deepmp_edge.core import robot
from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics


def test_the_vector_fast_path_returns_the_array_and_rejects_what_as_array_rejects():
    x = np.array([0.1, 0.2, 0.3])
    assert robot._vector("position", x, (3,)) is x
    np.testing.assert_array_equal(robot._vector("position", [1, 2, 3], (3,)), [1.0, 2.0, 3.0])
    assert robot._vector("position", np.array([1, 2, 3]), (3,)).dtype == np.float64
    for bad, match in ((np.array([0.1, np.nan, 0.3]), "position: contains 1 NaN"),
                       (np.array([np.inf, -np.inf, 0.0]), "position: contains 2 NaN"),
                       (np.zeros(4), r"position: expected shape \(3\)"), (np.zeros((3, 1)), "expected shape"),
                       (np.array(["a", "b", "c"]), "real numeric")):
        with pytest.raises(ValueError, match=match):
            robot._vector("position", bad, (3,))
    big = np.array([1e308, 1e308, 0.0])  # finite entries whose sum overflows: accepted, as by as_array
    assert robot._vector("position", big, (3,)) is big
    with pytest.raises(ValueError, match="q0: contains"):
        inverse_kinematics(np.array([0.4, 0.0, 0.3]), q0=np.r_[HOME[:6], np.nan])


def _targets():
    """A reachable 6-DoF target, a 5-DoF one, and an unreachable one."""
    p, r = forward_kinematics(HOME + np.array([0.2, 0.1, -0.1, 0.15, 0.1, -0.1, 0.2]))
    return [dict(position=p, rotation=r, q0=HOME, rest_gain=0.1),
            dict(position=p + [0.02, -0.01, 0.0], axis=r[:, 2], q0=HOME),
            dict(position=np.array([2.0, 0.0, 0.5]), q0=HOME)]


def _solve(kw):
    try:
        return inverse_kinematics(**kw)
    except IKError as exc:
        return ("fail", str(exc))


def _same(a, b):
    return a == b if isinstance(a, tuple) or isinstance(b, tuple) else np.array_equal(a, b)


def test_a_call_gives_the_same_posture_whatever_came_before_it():
    targets = _targets()
    alone = [_solve(kw) for kw in targets]
    assert isinstance(alone[2], tuple) and not isinstance(alone[0], tuple) and not isinstance(alone[1], tuple)
    fk_alone = forward_kinematics(HOME + 0.3)
    rng = np.random.default_rng(4)
    for order in ([2, 0, 1], [1, 2, 0], [0, 0, 2, 1, 1]):
        for i in order:
            assert _same(_solve(targets[i]), alone[i]), i
            forward_kinematics(HOME + rng.normal(0, 0.3, (3, 7)))  # the same Data, other postures between
            got = forward_kinematics(HOME + 0.3)
            assert np.array_equal(got[0], fk_alone[0]) and np.array_equal(got[1], fk_alone[1])
    out = {}

    def other_thread():  # its own Data: the same results there
        out["got"] = [_solve(kw) for kw in reversed(targets)]

    th = threading.Thread(target=other_thread)
    th.start()
    th.join()
    assert all(_same(g, a) for g, a in zip(out["got"], reversed(alone)))
