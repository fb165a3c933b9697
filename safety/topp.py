"""Time-optimal path parameterisation (TOPP-RA) of a joint path under box limits, in numpy.

The problem stage 4 hands to TOPP-RA (:mod:`deepmp_edge.safety.retime`): a joint path q(s),
s in [0, 1], given by its phase derivatives q'(s), q''(s) on a grid s_0 < ... < s_N, rest to
rest (sdot = 0 at both ends), under

- a joint velocity bound per gridpoint and joint, |q_j'(s_i)| sdot_i <= v_ij (the scaled
  Franka limit and the contact-speed cap folded into it by the stage), i.e. with x = sdot^2
  the box x_i <= X_i = min_j (v_ij / |q_j'(s_i)|)^2;
- joint acceleration limits |q_j'(s) u + q_j''(s) x| <= a_j (u = sddot), discretised as
  toppra's ``JointAccelerationConstraint`` does by default (``Interpolation``): on segment i
  the constant u holds the limits at s_i with x_i and at s_{i+1} with x_i + 2 Delta_i u.

Reachability analysis (Pham & Pham 2018, toppra's ``TOPPRA.compute_parameterization``):
backward controllable sets K_i = [0, k_i] (k_N = 0), then a greedy forward pass that takes the
largest u whose next state stays controllable. Each stage is a 2-variable LP in (u, x); here it
is solved in closed form, vectorised over the joints, instead of by a generic LP solver:

- eliminating u (Fourier-Motzkin) leaves one inequality in x per pair (upper bound on u, lower
  bound on u). Pairs of two acceleration rows, and of an acceleration row with x_{i+1} >= 0, do
  not depend on k_{i+1}: their bound on x is computed for every stage at once (the feasible
  set, with the velocity box). Pairs with x_{i+1} <= k_{i+1} give x_i <= alpha k_{i+1} + beta,
  so the backward pass is k_i = min(static_i, min_l(alpha_il k_{i+1} + beta_il)): one small
  vector expression per stage.
- the forward step at x_i is u_i = min(min_l (a_l - b_l x_i) / a'_l, (k_{i+1} - x_i) / 2 Delta_i),
  then toppra's own guard x_{i+1} = clip(max(x - 1e-8, 0.9999 x), 0, k_{i+1}).

The lower end of every K_i is 0 (x = u = 0 meets every row: the limits are symmetric and
positive), so only upper ends are propagated.

Why this grid. It is the caller's: stage 4 passes ``retime_grid`` points (150, the ProMP's own
sample grid, which stage 3 always checks, so its forward kinematics are reused). TOPP-RA holds
its limits at the gridpoints only (velocity: at s_i; acceleration: at both ends of each
segment); between them the path's derivatives change little (<= 10 basis functions of width
0.5 / (N - 1)^2), the stage plans within ``velocity_scale`` / ``acceleration_scale`` (0.5) of the
full limits, and stage 5 then re-measures every 1 kHz sample of the filtered time law against
the full limits (and stage 6 again, independently), retrying with lower scales on a violation.
So the grid only has to make the first attempt pass; nothing is guaranteed by it alone.

:func:`parameterize` is checked against toppra (the reference, kept as a dependency for the
benchmark and ``tests/safety/test_topp.py``): same controllable sets and sdot up to
floating point on random and recorded paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.errors import Refusal

__all__ = ["PathNotTraversable", "Parameterisation", "parameterize"]

#: Largest squared path speed where no joint moves (toppra's JVEL_MAXSD = 1e8, squared).
MAX_X = 1e16
#: toppra's forward-pass guard against numerical drift (``TINY``, and the relative 1e-4).
TINY = 1e-8
#: How often the forward pass lowers x_i when its LP is infeasible by rounding (toppra: 10).
MAX_TRIES = 10

_PAIRS: dict = {}  # row count -> the index pairs k < l (np.triu_indices)


class PathNotTraversable(Refusal):
    """No rest-to-rest time law meets the limits on this path (the stage refuses, or retries).

    Attributes
    ----------
    index : int
        The gridpoint where the controllable speed falls to zero (or the forward pass fails).
    """

    def __init__(self, reason: str, index: int):
        super().__init__(reason)
        self.reason = reason
        self.index = index


@dataclass(frozen=True)
class Parameterisation:
    """A TOPP-RA result on a grid of N + 1 points.

    Attributes
    ----------
    sd : array, shape (N + 1,), sdot at the gridpoints (0 at both ends)
    sdd : array, shape (N,), the constant sddot on each segment
    controllable : array, shape (N + 1,), upper end of each controllable set K_i (x = sdot^2)
    feasible : array, shape (N + 1,), upper end of the stage's own feasible set (no K_{i+1})
    """

    sd: np.ndarray
    sdd: np.ndarray
    controllable: np.ndarray
    feasible: np.ndarray


def _stage_rows(dq: np.ndarray, ddq: np.ndarray, deltas: np.ndarray, amax: np.ndarray):
    """Acceleration rows of every stage, signed so that A >= 0: |A u + B x| <= C.

    Returns A, B, C, shape (N, 2n) each: rows 0..n-1 the limits at s_i, rows n..2n-1 at s_{i+1}
    with x_{i+1} = x_i + 2 Delta_i u (toppra's Interpolation scheme).
    """
    a = np.concatenate([dq[:-1], dq[1:] + 2.0 * deltas[:, None] * ddq[1:]], axis=1)  # [N, 2n]
    b = np.concatenate([ddq[:-1], ddq[1:]], axis=1)  # [N, 2n]
    sign = np.where(a < 0, -1.0, 1.0)
    c = np.broadcast_to(np.concatenate([amax, amax]), a.shape)
    return a * sign, b * sign, c


def parameterize(grid: np.ndarray, dq: np.ndarray, ddq: np.ndarray, vmax: np.ndarray,
                 amax: np.ndarray) -> Parameterisation:
    """Time-optimal rest-to-rest parameterisation of a path under box limits.

    Parameters
    ----------
    grid : array, shape (N + 1,), increasing path positions (s_0 .. s_N)
    dq, ddq : arrays, shape (N + 1, n), q'(s_i) and q''(s_i)
    vmax : array, shape (N + 1, n) or (n,), joint velocity bound at each gridpoint (> 0)
    amax : array, shape (n,), joint acceleration bound (> 0)

    Returns
    -------
    Parameterisation

    Raises
    ------
    PathNotTraversable
        Non-finite path data, or the controllable speed is zero at an inner gridpoint (the
        path cannot pass it), or the forward pass fails after ``MAX_TRIES`` reductions.
    ValueError
        Malformed shapes or non-positive limits (a caller's bug).
    """
    grid = np.asarray(grid, dtype=float)
    dq, ddq = np.asarray(dq, dtype=float), np.asarray(ddq, dtype=float)
    n_pts, n = dq.shape
    vmax = np.broadcast_to(np.asarray(vmax, dtype=float), (n_pts, n))
    amax = np.asarray(amax, dtype=float)
    if grid.shape != (n_pts,) or ddq.shape != dq.shape or amax.shape != (n,) or n_pts < 2:
        raise ValueError(f"parameterize: grid {grid.shape}, dq {dq.shape}, ddq {ddq.shape}, amax {amax.shape}")
    if np.any(amax <= 0) or np.any(vmax <= 0):
        raise ValueError("parameterize: limits must be positive")
    if not (np.all(np.isfinite(dq)) and np.all(np.isfinite(ddq)) and np.all(np.isfinite(grid))):
        raise PathNotTraversable("the path's derivatives are not finite", 0)
    deltas = np.diff(grid)  # [N]
    if np.any(deltas <= 0):
        raise ValueError("parameterize: grid must increase strictly")

    # velocity box X_i (x <= X_i), as toppra's JointVelocityConstraintVarying builds it
    adq = np.abs(dq)
    with np.errstate(divide="ignore"):
        sd_box = np.where(adq > 0, vmax / adq, np.inf).min(axis=1)  # [N + 1]
    x_box = np.minimum(sd_box, np.sqrt(MAX_X)) ** 2

    a, b, c = _stage_rows(dq, ddq, deltas, amax)  # [N, R], R = 2n
    two_d = 2.0 * deltas[:, None]  # [N, 1]
    # a pair of rows k < l: x |B_k A_l - B_l A_k| <= C_l A_k + C_k A_l (u eliminated between the
    # upper bound of one and the lower bound of the other, in whichever order bounds x)
    rk, rl = _PAIRS.get(a.shape[1]) or _PAIRS.setdefault(a.shape[1], np.triu_indices(a.shape[1], 1))
    ak, al, bk, bl, ck, cl = a[:, rk], a[:, rl], b[:, rk], b[:, rl], c[:, rk], c[:, rl]  # [N, R (R - 1) / 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        static = np.fmin.reduce((cl * ak + ck * al) / np.abs(bk * al - bl * ak), axis=1)  # [N] (0 / 0: no bound)
        static[np.isnan(static)] = np.inf
        # an acceleration upper row with x_{i+1} >= 0: x (2 Delta B_k - A_k) <= 2 Delta C_k
        m0 = two_d * b - a
        static = np.minimum(static, np.where(m0 > 0, two_d * c / m0, np.inf).min(axis=1))
        # a row without u (A = 0): |B| x <= C
        static = np.minimum(static, np.where((a == 0) & (b != 0), c / np.abs(b), np.inf).min(axis=1))
        # x_{i+1} <= k_{i+1} with a lower row l: x (A_l - 2 Delta B_l) <= A_l k_{i+1} + 2 Delta C_l
        m1 = a - two_d * b
        alpha = np.where(m1 > 0, a / m1, 0.0)  # [N, R]
        beta = np.where(m1 > 0, two_d * c / m1, np.inf)
    feasible = np.minimum(x_box, np.r_[static, np.inf])  # [N + 1]

    n_seg = n_pts - 1
    k = _backward(feasible, alpha, beta)
    inner = np.flatnonzero(k[1:-1] <= 0.0)
    if len(inner):
        i = int(inner[0]) + 1
        raise PathNotTraversable(f"no speed is controllable at gridpoint {i} of {n_pts} (s = {grid[i]:.4f})", i)

    # forward: the largest u keeping x_{i+1} controllable; u <= (C - B x) / A on rows with A > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        pos = a > 0
        cu = np.where(pos, c / a, np.inf)  # [N, R]
        du = np.where(pos, b / a, 0.0)
    x, u = _forward(k, deltas, cu, du)
    return Parameterisation(sd=np.sqrt(x), sdd=u, controllable=k, feasible=feasible)


def _envelope_rows(p: np.ndarray, q: np.ndarray, top: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows that decide min_r (p_r y + q_r) for y in [0, top_i], per stage.

    p, q : arrays, shape (N, R), finite p; q may be +inf (a row that bounds nothing)
    top : array, shape (N,), finite, >= 0

    Returns (r0, r1, full), shapes (N,): the smallest row at y = 0 and at y = top (first index
    on ties), and whether another row dips below min(row r0, row r1) where those two cross, in
    which case the stage needs all its rows. Otherwise the minimum is exactly that of rows r0
    and r1: the lower envelope of lines is concave, so one line smallest at both ends is the
    envelope, and a line below the tent of two lines somewhere is below it at the apex.
    """
    v0 = q  # [N, R]
    with np.errstate(invalid="ignore"):
        v1 = p * top[:, None] + q
    r0, r1 = np.argmin(v0, axis=1), np.argmin(v1, axis=1)
    full = np.zeros(len(p), dtype=bool)
    two = np.flatnonzero(r0 != r1)
    if len(two):
        i, a, b = two, r0[two], r1[two]
        dp = p[i, b] - p[i, a]  # < 0 where both are finite: b starts higher and ends lower
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.where(dp < 0, (q[i, a] - q[i, b]) / dp, top[i])  # apex of the tent
            y = np.clip(np.nan_to_num(y, nan=0.0, posinf=0.0), 0.0, top[i])
            apex = np.minimum(p[i, a] * y + q[i, a], p[i, b] * y + q[i, b])
            below = (p[i] * y[:, None] + q[i]) < apex[:, None] - 1e-12 * np.abs(apex[:, None])
        full[i] = np.any(below, axis=1)
    return r0, r1, full


def _pick(p: np.ndarray, q: np.ndarray, top: np.ndarray) -> list:
    """Per stage, the rows [(p, q), ...] (Python floats) that decide min over y in [0, top_i]."""
    r0, r1, full = _envelope_rows(p, q, top)
    n = np.arange(len(p))
    p0, q0, p1, q1 = p[n, r0].tolist(), q[n, r0].tolist(), p[n, r1].tolist(), q[n, r1].tolist()
    rows = [[(a, b)] if a == c and b == d else [(a, b), (c, d)] for a, b, c, d in zip(p0, q0, p1, q1)]
    for i in np.flatnonzero(full).tolist():
        rows[i] = [(a, b) for a, b in zip(p[i].tolist(), q[i].tolist()) if b != np.inf]
    return rows


def _backward(feasible: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """k_i = min(feasible_i, min_l(alpha_il k_{i+1} + beta_il)), k_N = 0: shape (N + 1,).

    A scalar recursion in plain Python floats over the rows that can decide it for k_{i+1} in
    [0, feasible_{i+1}] (:func:`_envelope_rows`; feasible_i is a row of slope 0): one or two
    of the 2n + 1 rows almost everywhere."""
    n_seg = len(alpha)
    p = np.concatenate([alpha, np.zeros((n_seg, 1))], axis=1)  # [N, R + 1]
    q = np.concatenate([beta, feasible[:-1, None]], axis=1)
    rows = _pick(p, q, feasible[1:])
    k = [0.0] * (n_seg + 1)
    nxt = 0.0
    for i in range(n_seg - 1, -1, -1):
        r = rows[i]
        best = r[0][0] * nxt + r[0][1]
        for al, be in r[1:]:
            t = al * nxt + be
            if t < best:
                best = t
        k[i] = nxt = best
    return np.array(k)


def _forward(k: np.ndarray, deltas: np.ndarray, cu: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The greedy forward pass from x_0 = 0: x (N + 1,) and u (N,), as toppra's (its guard and
    its retries included); rows (cu - du x) are the upper bounds on u, (- cu - du x) the lower.

    The loop takes u_i = min over the rows (and (k_{i+1} - x_i) / 2 Delta_i) that can decide it
    for x_i in [0, k_i] (:func:`_envelope_rows`); the lower bounds are then checked for all
    stages at once, and only if one fails (rounding) the loop is rerun with every row, testing
    them at each step with toppra's retries."""
    two_d = 2.0 * deltas
    p = np.concatenate([-du, -1.0 / two_d[:, None]], axis=1)  # u <= p x + q
    q = np.concatenate([cu, (k[1:] / two_d)[:, None]], axis=1)
    x, u = _forward_loop(k, two_d, _pick(p, q, k[:-1]), None)
    lo = np.maximum((-cu - du * x[:-1, None]).max(axis=1), -x[:-1] / two_d)
    if np.all(u >= lo - 1e-9 * np.maximum(1.0, np.abs(lo))):
        return x, u
    every = [[(a, b) for a, b in zip(pr, qr) if b != np.inf] for pr, qr in zip(p.tolist(), q.tolist())]
    return _forward_loop(k, two_d, every, cu)


def _forward_loop(k: np.ndarray, two_d: np.ndarray, rows: list, cu: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The forward recursion u_i = min over ``rows`` [(p, q), ...] of p x_i + q; with ``cu``
    (N, R) the lower bounds (-2 q - p x on the acceleration rows, and -x / 2 Delta) are tested
    at every step and x_i lowered (toppra's MAX_TRIES retries) where they fail."""
    n_seg = len(two_d)
    kk, dd = k.tolist(), two_d.tolist()
    x = [0.0] * (n_seg + 1)
    u = [0.0] * n_seg
    xi = 0.0
    for i in range(n_seg):
        d2, tries, r = dd[i], 0, rows[i]
        while True:
            hi = r[0][0] * xi + r[0][1]
            for a, b in r[1:]:
                t = a * xi + b
                if t < hi:
                    hi = t
            if cu is None:
                break
            lo = -xi / d2
            for a, b in r[:-1]:  # acceleration rows (p, q) = (-du, cu): u >= -cu - du x = p x - q
                t = a * xi - b
                if t > lo:
                    lo = t
            if hi >= lo - 1e-9 * max(1.0, abs(lo)):
                break
            if tries == MAX_TRIES:
                raise PathNotTraversable(f"forward pass infeasible at gridpoint {i} of {n_seg + 1}", i)
            xi, tries = max(xi - TINY, 0.999 * xi), tries + 1
        x[i], u[i] = xi, hi
        nxt = xi + d2 * hi
        nxt = max(nxt - TINY, 0.9999 * nxt)
        xi = x[i + 1] = min(kk[i + 1], max(0.0, nxt))
    return np.array(x), np.array(u)
