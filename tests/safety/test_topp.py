"""safety.topp (our numpy TOPP-RA) against toppra, the reference it replaces in the runtime.

Paths: random ProMP curves in the product's two weight spaces (RTP: 8 basis functions, WPP and
transfers: 20) under random scales and contact-speed caps, and the 31 retiming inputs recorded
from two warm exams of the demo scene (``topp_paths.npz``: projected weights, the ProMP config,
and which of the 150 gridpoints stage 3 found near the phantom; seeds 7 and 11, the reach, the
wedges and the transfers).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deepmp_edge.core import promp
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME, load_panda
from deepmp_edge.safety import SafetyConfig
from deepmp_edge.safety import retime as R
from deepmp_edge.safety.topp import PathNotTraversable, parameterize

LIM = load_panda().limits
CFG = SafetyConfig.load()
GRID = np.linspace(0.0, 1.0, CFG.retime_grid)
RECORDED = Path(__file__).with_name("topp_paths.npz")
#: The product's weight spaces (RTP; WPP and transfers).
SPACES = (ProMPConfig(n_basis=8, width=0.01020408163265306), ProMPConfig(n_basis=20, width=0.0013850415512465372))


def _recorded() -> list[tuple[np.ndarray, ProMPConfig, np.ndarray, str]]:
    d = np.load(RECORDED)
    out = []
    for w, nb, width, near, src in zip(d["weights"], d["n_basis"], d["width"], d["near"], d["source"]):
        cfg = ProMPConfig(n_basis=int(nb), width=float(width))
        out.append((w[: 7 * int(nb)], cfg, near, str(src)))
    return out


def _random(n: int, seed: int) -> list[tuple[np.ndarray, ProMPConfig, np.ndarray, str]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        cfg = SPACES[i % 2]
        amp = rng.uniform(0.02, 1.0)
        steps = rng.normal(size=(7, cfg.n_basis)) / np.sqrt(cfg.n_basis)
        w = (HOME[:, None] + amp * np.cumsum(steps, axis=1)).ravel()
        near = np.zeros(len(GRID), dtype=bool)
        if rng.random() < 0.7:
            a = int(rng.integers(0, len(GRID)))
            near[a : a + int(rng.integers(1, len(GRID)))] = True
        out.append((w, cfg, near, f"random {i}"))
    return out


def _problem(w, cfg, near, vscale, ascale, fscale):
    """Stage 4's TOPP-RA problem on GRID: derivatives, velocity bounds (S, 7), acceleration bound."""
    on = promp.trajectory_derivatives(w, cfg, GRID, 2)
    dp = R.contact_speed_profile(w, cfg, GRID)
    caps = np.where(near, CFG.approach_speed, CFG.free_speed) * fscale
    return on, dp, caps, R._velocity_bounds(LIM, caps, dp, on[1], vscale), LIM.acceleration * ascale


def _duration(sd: np.ndarray) -> float:
    sd = np.clip(sd, 0.0, None)
    sd[0] = sd[-1] = 0.0
    return R._time_law(GRID, sd, 1000.0)[1]


def _gridpoint_excess(sd, dq, ddq, vmax, amax) -> float:
    """Largest relative excess of a limit at the gridpoints: velocity at each, acceleration at
    both ends of each segment with the segment's constant sddot (TOPP-RA's discretisation)."""
    x = sd**2
    u = np.diff(x) / (2.0 * np.diff(GRID))
    vel = np.abs(dq) * sd[:, None] / vmax
    acc0 = np.abs(dq[:-1] * u[:, None] + ddq[:-1] * x[:-1, None]) / amax
    acc1 = np.abs(dq[1:] * u[:, None] + ddq[1:] * x[1:, None]) / amax
    return float(max(vel.max(), acc0.max(), acc1.max()) - 1.0)


CASES = _recorded() + _random(60, seed=12)


def test_the_recorded_exam_paths_are_all_there():
    rec = _recorded()
    assert len(rec) == 31
    tasks = {src.split(":")[0] for *_, src in rec}
    assert tasks == {"exam7", "exam11"}
    assert all(len(w) == 7 * cfg.n_basis and np.all(np.isfinite(w)) for w, cfg, _, _ in rec)


@pytest.mark.parametrize("scales", [(0.5, 0.5, 0.8), (1.0, 1.0, 1.0), (0.2, 0.35, 0.5)])
def test_topp_matches_toppra_on_random_and_recorded_paths(scales):
    """Same sdot as toppra up to floating point (toppra's Seidel LPs vs our closed form), so the
    duration is within 1e-6 of toppra's (the issue asks within 1 % or shorter), and every limit
    holds at the gridpoints as TOPP-RA discretises them (up to toppra's own 1e-8 guard)."""
    worst = 0.0
    for w, cfg, near, src in CASES:
        on, dp, caps, vmax, amax = _problem(w, cfg, near, *scales)
        ours = parameterize(GRID, on[1], on[2], vmax, amax)
        ref = R._run_toppra(w, cfg, LIM, caps, dp, GRID, scales[0], scales[1], on)
        assert ref is not None, src
        assert ours.sd[0] == 0.0 and ours.sd[-1] == 0.0
        # the 1e-8 guard on x_{i+1} (toppra's, kept) shifts the implied sddot by ~1e-6 relative
        assert _gridpoint_excess(ours.sd, on[1], on[2], vmax, amax) <= 1e-6, src
        rel = _duration(ours.sd) / _duration(ref) - 1.0
        assert rel <= 0.01, src
        worst = max(worst, abs(rel))
        np.testing.assert_allclose(ours.sd, ref, rtol=1e-5, atol=1e-6 * ref.max(), err_msg=src)
    assert worst <= 1e-6


@pytest.mark.parametrize("case", [0, 1, 4, 14, 15, 30, 31, 32])
def test_the_stage_with_topp_meets_every_limit_at_1khz_as_with_toppra(case):
    """Stages 4-5 end to end with our TOPP-RA and with toppra on the same inputs: both accepted,
    every 1 kHz ratio (velocity, acceleration, jerk, contact speed) <= 1, durations within 1 %."""
    w, cfg, near, src = CASES[case]
    gap = np.where(near, 0.0, 1.0)  # stage 3's gap on the grid itself: near where it is < approach_distance
    runs = [R._run_retime(w, cfg, GRID, gap, CFG, LIM, None, reference=ref) for ref in (False, True)]
    for out in runs:
        assert out.refusal is None, (src, out.refusal)
        ratios = {c.name: c.value for c in out.checks if c.name.endswith("_ratio")}
        assert len(ratios) == 4 and max(ratios.values()) <= 1.0, (src, ratios)
    ours, ref = (out.result for out in runs)
    assert len(ours.t) <= 1.01 * len(ref.t), src
    np.testing.assert_allclose(ours.q[[0, -1]], ref.q[[0, -1]], atol=1e-12)


def test_a_straight_path_gets_the_bang_bang_law():
    """q(s) = q0 + s d (q'' = 0): x = sdot^2 is min(2 a s, v^2, 2 a (1 - s)) exactly at the
    gridpoints, with a, v the tightest joint's acceleration and velocity in phase units (the
    interpolated acceleration rows are exact on a straight line)."""
    d = np.array([0.8, -0.4, 0.2, 1.0, 0.0, -0.6, 0.3])
    dq = np.broadcast_to(d, (len(GRID), 7))
    vmax, amax = LIM.velocity * 0.5, LIM.acceleration * 0.5
    res = parameterize(GRID, dq, np.zeros_like(dq), vmax, amax)
    moving = d != 0
    a, v = np.min(amax[moving] / np.abs(d[moving])), np.min(vmax[moving] / np.abs(d[moving]))
    expect = np.minimum(np.minimum(2 * a * GRID, v**2), 2 * a * (1 - GRID))
    np.testing.assert_allclose(res.sd**2, expect, rtol=1e-6, atol=1e-7)
    assert np.all(res.sd**2 <= res.controllable + 1e-15) and np.all(res.controllable <= res.feasible + 1e-15)


def test_the_controllable_sets_are_the_largest_speeds_that_can_still_stop():
    """Raising any gridpoint's x above K_i makes it impossible to reach rest within the limits:
    from x = K_i (1 + 1e-3) the hardest braking at every later stage leaves x > 0 at the end or
    breaks a row; from x = K_i it stops (checked by the same rows)."""
    w, cfg, near, _ = CASES[3]
    on, _, _, vmax, amax = _problem(w, cfg, near, 0.5, 0.5, 0.8)
    res = parameterize(GRID, on[1], on[2], vmax, amax)
    dq, ddq, deltas = on[1], on[2], np.diff(GRID)

    def brake(i: int, x: float) -> bool:
        if x > res.feasible[i] * (1 + 1e-9):
            return False
        for j in range(i, len(deltas)):
            # smallest u with both ends' rows satisfied (each row: |A u + B x| <= C)
            a = np.r_[dq[j], dq[j + 1] + 2 * deltas[j] * ddq[j + 1]]
            b = np.r_[ddq[j], ddq[j + 1]]
            c = np.r_[amax, amax]
            lo = np.where(a > 0, (-c - b * x) / a, np.where(a < 0, (c - b * x) / a, -np.inf)).max()
            hi = np.where(a > 0, (c - b * x) / a, np.where(a < 0, (-c - b * x) / a, np.inf)).min()
            if lo > hi + 1e-12 or np.any((a == 0) & (np.abs(b * x) > c)):
                return False
            x = max(x + 2 * deltas[j] * lo, 0.0)
            if x > res.feasible[j + 1] * (1 + 1e-9):
                return False
        return x <= 1e-9

    for i in (10, 60, 120):
        assert brake(i, res.controllable[i])
        assert not brake(i, res.controllable[i] * 1.001)


def test_non_finite_path_is_a_typed_refusal():
    dq = np.ones((len(GRID), 7))
    dq[40, 2] = np.nan
    with pytest.raises(PathNotTraversable) as info:
        parameterize(GRID, dq, np.zeros_like(dq), LIM.velocity, LIM.acceleration)
    assert info.value.exit_code == 3 and "not finite" in str(info.value)


def test_malformed_inputs_are_value_errors():
    dq = np.ones((len(GRID), 7))
    with pytest.raises(ValueError):
        parameterize(GRID[:-1], dq, dq, LIM.velocity, LIM.acceleration)
    with pytest.raises(ValueError):
        parameterize(GRID, dq, dq, LIM.velocity, -LIM.acceleration)
    with pytest.raises(ValueError):
        parameterize(GRID[::-1], dq, dq, LIM.velocity, LIM.acceleration)


def test_the_runtime_never_imports_toppra():
    """Planning a reach (stages 1-6) leaves toppra and scipy unimported (the cold-start gain)."""
    import subprocess
    import sys

    code = ("import sys\n"
            "from deepmp_edge.core import promp\n"
            "from deepmp_edge.core.robot import HOME\n"
            "from deepmp_edge.safety import SafetyConfig, Scene, make_safe\n"
            "from deepmp_edge.sim.dome import contact_pose, dome_mesh, reach\n"
            "cfg = promp.ProMPConfig.for_task('rtp')\n"
            "v, f = dome_mesh()\n"
            "p = make_safe(reach(contact_pose(0.002)), HOME, Scene(0.0, v, f), 'rtp', SafetyConfig.load(), cfg)\n"
            "print(p.duration > 0, 'toppra' in sys.modules, 'scipy.interpolate' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "True False False"


def test_the_forward_pass_lowers_x_where_rounding_made_a_stage_infeasible():
    """Given controllable sets slightly too large (1e-6 relative, more than rounding makes them),
    the fast forward pass leaves a lower bound on sddot broken somewhere; the checked pass then
    lowers x_i as toppra does (0.1 % per try) and ends with every row satisfied. Far too large
    sets (1e-5: braking at gridpoint 10 needs more than toppra's 10 tries) are a typed refusal."""
    from deepmp_edge.safety import topp

    w, cfg, near, _ = CASES[3]
    on, _, _, vmax, amax = _problem(w, cfg, near, 0.5, 0.5, 0.8)
    res = parameterize(GRID, on[1], on[2], vmax, amax)
    deltas = np.diff(GRID)
    a, b, c = topp._stage_rows(on[1], on[2], deltas, amax)
    with np.errstate(divide="ignore", invalid="ignore"):
        cu, du = np.where(a > 0, c / a, np.inf), np.where(a > 0, b / a, 0.0)
    k = res.controllable * (1 + 1e-6)
    x, u = topp._forward(k, deltas, cu, du)
    lo = np.maximum(np.where(np.isfinite(cu), -cu - du * x[:-1, None], -np.inf).max(axis=1), -x[:-1] / (2 * deltas))
    hi = np.minimum((cu - du * x[:-1, None]).min(axis=1), (k[1:] - x[:-1]) / (2 * deltas))
    assert np.all(u >= lo - 1e-9 * np.maximum(1.0, np.abs(lo))) and np.all(u <= hi + 1e-12)
    fast, _ = topp._forward_loop(k, 2 * deltas, topp._pick(np.concatenate([-du, -1 / (2 * deltas)[:, None]], axis=1),
                                                          np.concatenate([cu, (k[1:] / (2 * deltas))[:, None]], axis=1),
                                                          k[:-1]), None)
    assert not np.array_equal(fast, x)  # the retries did change the law
    with pytest.raises(PathNotTraversable):
        topp._forward(res.controllable * (1 + 1e-5), deltas, cu, du)
