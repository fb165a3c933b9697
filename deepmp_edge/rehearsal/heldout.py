"""The robustness sweep on held-out examinations (``deepmp-edge bench rehearsal``).

Scenes are drawn fresh from a seed never used in development, exactly as ``bench task`` draws
its exam scenes (one of the WPP configurations I-IV moved up to 15 mm and turned up to
0.15 rad, freshly rendered), planned by the public API (``plan_exam``, partial exams allowed,
as ``plan --task exam --allow-partial``), written to a plan file and rehearsed from that file
and the depth image, as ``deepmp-edge rehearse --sweep`` does: stiffness x0.5 / x1 / x2 and skin
offset -3 / 0 / +3 mm. Per exam: the worst patch force of each sweep case, the rules that failed,
the wedges' contact share (do they still palpate with the skin 3 mm lower?), the time the force
clip was active, and the rehearsal's wall and CPU time (nominal; whole sweep).

Optionally (``shift``) the sweep is repeated with every offset shifted by ``shift`` metres: a
skin offset is the plan pressing that much deeper, so a shift of +5 mm measures what an 8 mm
planned indentation (instead of the planner's 3 mm) would do under the same uncertainty. This is
a measurement for the planner's owner; the planner is not changed here.

Rates come with Wilson 95 % intervals, medians with percentile-bootstrap 95 % intervals.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepmp_edge.core.errors import Refusal
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.plan_file import write_plans
from deepmp_edge.planning.planner import Planner
from deepmp_edge.rehearsal import SWEEP_OFFSETS, SWEEP_STIFFNESS, RehearsalConfig, load_plan, rehearse_plan, scene_for_depth
from deepmp_edge.sim.demonstrations import WPP_CONFIGURATIONS
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene

__all__ = ["HeldoutOptions", "run_heldout", "heldout_markdown", "wilson"]


@dataclass(frozen=True)
class HeldoutOptions:
    """``exams`` scenes from ``seed``; plan files and depth images kept in ``workdir``."""

    seed: int = 41017
    exams: int = 20
    threads: int = 2
    shift: float = 0.0
    workdir: str = "out/rehearsal-bench"
    cli_timing: bool = True  # also time `deepmp-edge rehearse PLAN --depth DEPTH` cold, as a user runs it


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float, float]:
    """Share and its Wilson score interval (NaN for n = 0)."""
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(p), float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _median_ci(v, n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    v = np.asarray(v, dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    boots = np.median(v[rng.integers(0, len(v), (n, len(v)))], axis=1)
    return float(np.median(v)), float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def _exam_scene(rng: np.random.Generator):
    """As ``bench task``: a WPP configuration moved up to 15 mm and turned up to 0.15 rad."""
    x, y, yaw = list(WPP_CONFIGURATIONS.values())[int(rng.integers(0, 4))]
    ph = Phantom(x + rng.uniform(-0.015, 0.015), y + rng.uniform(-0.015, 0.015), yaw + rng.uniform(-0.15, 0.15))
    rgb, depth = render_scene(ph, rng)
    return rgb, depth


def plan_exams(opts: HeldoutOptions, log=print) -> list[dict]:
    """Plan the held-out exams; write ``exam_NN.json`` and ``depth_NN.npy`` into the workdir.

    The records go to ``planned.json`` there; a later run with the same seed and count reuses
    them (planning takes most of the time; the rehearsal is what changes)."""
    work = Path(opts.workdir)
    work.mkdir(parents=True, exist_ok=True)
    index = work / "planned.json"
    if index.is_file():
        old = json.loads(index.read_text())
        if old.get("seed") == opts.seed and old.get("exams") == opts.exams:
            log(f"reusing the {opts.exams} planned exams of seed {opts.seed} in {work}")
            return old["records"]
    planner = Planner()
    rng = np.random.default_rng(opts.seed)
    out = []
    for i in range(opts.exams):
        rgb, depth = _exam_scene(rng)
        rec = {"index": i, "plan": str(work / f"exam_{i:02d}.json"), "depth": str(work / f"depth_{i:02d}.npy")}
        t0 = time.perf_counter()
        try:
            exam = plan_exam(planner, rgb, depth, allow_partial=True)
        except Refusal as exc:
            rec.update(emitted=False, reason=str(exc)[:200])
            log(f"exam {i + 1}/{opts.exams}: refused by the planner: {str(exc)[:100]}")
            out.append(rec)
            continue
        np.save(rec["depth"], depth)
        write_plans(rec["plan"], exam.segments, exam.skipped, exam=exam.summary())
        rec.update(emitted=True, wedges=len(exam.wedges), plan_seconds=time.perf_counter() - t0)
        log(f"exam {i + 1}/{opts.exams}: {len(exam.wedges)} wedges planned in {rec['plan_seconds']:.1f} s")
        out.append(rec)
    index.write_text(json.dumps({"seed": opts.seed, "exams": opts.exams, "records": out}))
    return out


def _sweep(plan: str, depth, scene, offset: float, threads: int) -> dict:
    w, c = time.perf_counter(), time.process_time()
    rep = rehearse_plan(plan, depth, scene=scene, skin_offset=offset, sweep=True, threads=threads, raise_on_fail=False)
    return {"report": rep, "wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c}


def cold_cli(plan: str, depth: str) -> dict:
    """Wall and CPU time (user + system, the child's own) of ``deepmp-edge rehearse PLAN --depth
    DEPTH`` in a fresh process: interpreter start, imports, plan file, scene, simulation, report."""
    script = Path(sys.executable).with_name("deepmp-edge")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-c", "from deepmp_edge.cli import main; main()"]
    before = os.times()
    w = time.perf_counter()
    res = subprocess.run(cmd + ["rehearse", plan, "--depth", depth], capture_output=True, text=True)
    wall = time.perf_counter() - w
    after = os.times()
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return {"wall_s": wall, "cpu_s": cpu, "exit_code": res.returncode}


def rehearse_exams(records: list[dict], opts: HeldoutOptions, log=print) -> list[dict]:
    """Rehearse every emitted exam across the sweep (and the shifted sweep)."""
    for rec in records:
        if not rec.get("emitted"):
            continue
        depth = np.load(rec["depth"])
        scene = scene_for_depth(depth)
        tl = load_plan(rec["plan"])
        rec["plan_duration_s"] = float(tl.t[-1])
        w, c = time.perf_counter(), time.process_time()
        nominal = rehearse_plan(rec["plan"], depth, scene=scene, raise_on_fail=False)
        rec["nominal_wall_s"], rec["nominal_cpu_s"] = time.perf_counter() - w, time.process_time() - c
        if opts.cli_timing:
            rec["cli"] = cold_cli(rec["plan"], rec["depth"])
            log(f"exam {rec['index']}: cold CLI rehearse {rec['cli']['wall_s']:.2f} s wall / {rec['cli']['cpu_s']:.2f} s "
                f"CPU, exit {rec['cli']['exit_code']}")
        rec["nominal"] = {"passed": nominal.passed,
                          "segments": [{k: s[k] for k in ("index", "task", "peak_patch_force", "mean_patch_force",
                                                          "contact_share", "tracking_joint", "tracking_patch",
                                                          "peak_yield", "saturated_time")} for s in nominal.segments]}
        for name, off in (("sweep", 0.0), ("shifted", opts.shift)):
            if name == "shifted" and not opts.shift:
                continue
            res = _sweep(rec["plan"], depth, scene, off, opts.threads)
            sw = res["report"].sweep
            rec[name] = {"all_passed": sw["all_passed"], "worst_patch_force": sw["worst_patch_force"],
                         "worst_case": sw["worst_case"], "cases": sw["cases"], "wall_s": res["wall_s"],
                         "cpu_s": res["cpu_s"]}
            log(f"exam {rec['index']}: {name} {'passed' if sw['all_passed'] else 'FAILED'}, worst "
                f"{sw['worst_patch_force']:.2f} N, {res['wall_s']:.1f} s wall / {res['cpu_s']:.1f} s CPU")
    return records


def summarise(records: list[dict], opts: HeldoutOptions) -> dict:
    """Pass shares, worst forces per sweep case, times (see the module docstring)."""
    emitted = [r for r in records if r.get("emitted")]
    res = {"options": asdict(opts), "config": RehearsalConfig().to_dict(), "exams": len(records),
           "emitted": len(emitted), "planner_refusals": [r["reason"] for r in records if not r.get("emitted")],
           "per_exam": records}
    for name in ("sweep", "shifted"):
        done = [r for r in emitted if name in r]
        if not done:
            continue
        worst = [r[name]["worst_patch_force"] for r in done]
        cases = {}
        for f in SWEEP_STIFFNESS:
            for o in SWEEP_OFFSETS:
                rows = [c for r in done for c in r[name]["cases"]
                        if c["stiffness_factor"] == f and abs(c["skin_offset_m"] - o - (opts.shift if name == "shifted" else 0.0)) < 1e-9]
                if rows:
                    cases[f"x{f:g} {1000 * o:+.0f} mm"] = {
                        "worst_force": float(max(c["peak_patch_force"] for c in rows)),
                        "median_force": float(np.median([c["peak_patch_force"] for c in rows])),
                        "passed": int(sum(c["passed"] for c in rows)), "n": len(rows),
                        "min_wedge_contact_share": float(min(c.get("min_wedge_contact_share", np.nan) for c in rows)),
                        "median_wedge_contact_share": float(np.nanmedian([c.get("min_wedge_contact_share", np.nan)
                                                                          for c in rows])),
                        "failed_rules": sorted({x for c in rows for x in c["failed"]}),
                    }
        res[name] = {
            "pass_share": wilson(sum(r[name]["all_passed"] for r in done), len(done)),
            "worst_force_max": float(max(worst)),
            "worst_force_median": _median_ci(worst),
            "within_limit": wilson(sum(w <= RehearsalConfig().force_limit for w in worst), len(done)),
            "cases": cases,
            "wall_s_median": float(np.median([r[name]["wall_s"] for r in done])),
            "cpu_s_median": float(np.median([r[name]["cpu_s"] for r in done])),
        }
    if emitted:
        res["nominal_wall_s"] = [float(np.median([r["nominal_wall_s"] for r in emitted])), float(max(r["nominal_wall_s"] for r in emitted))]
        res["nominal_cpu_s"] = [float(np.median([r["nominal_cpu_s"] for r in emitted])), float(max(r["nominal_cpu_s"] for r in emitted))]
        res["plan_duration_s"] = [float(np.median([r["plan_duration_s"] for r in emitted])), float(max(r["plan_duration_s"] for r in emitted))]
        res["times"] = {"nominal_cpu_s": spread([r["nominal_cpu_s"] for r in emitted]),
                        "nominal_wall_s": spread([r["nominal_wall_s"] for r in emitted])}
        cli = [r["cli"] for r in emitted if "cli" in r]
        if cli:
            res["times"].update(cli_cpu_s=spread([c["cpu_s"] for c in cli]), cli_wall_s=spread([c["wall_s"] for c in cli]),
                                cli_exit_codes=sorted({c["exit_code"] for c in cli}))
    return res


def spread(v) -> dict:
    """min, 10th percentile, median, 90th percentile, max and n of a list of times."""
    v = np.asarray(v, dtype=float)
    return {"min": float(v.min()), "p10": float(np.percentile(v, 10)), "median": float(np.median(v)),
            "p90": float(np.percentile(v, 90)), "max": float(v.max()), "n": len(v)}


def _spread_text(d: dict) -> str:
    return (f"median {d['median']:.2f} s (min {d['min']:.2f}, p10 {d['p10']:.2f}, p90 {d['p90']:.2f}, max {d['max']:.2f}; "
            f"n = {d['n']})")


def run_heldout(opts: HeldoutOptions, log=print) -> dict:
    """Plan and rehearse the held-out exams; a JSON-able summary."""
    return summarise(rehearse_exams(plan_exams(opts, log), opts, log), opts)


def _ci(t) -> str:
    v, lo, hi = t
    return f"{v:.2f} [{lo:.2f}, {hi:.2f}]"


def heldout_markdown(res: dict, machine: str = "") -> str:
    """The summary as Markdown."""
    o, cfg = res["options"], res["config"]
    lines = [
        "# Rehearsal: robustness sweep on held-out examinations",
        "",
        f"Seed {o['seed']} (never used in development): {res['exams']} exam scenes, {res['emitted']} exams emitted by "
        f"the planner (partial exams allowed); each rehearsed from its plan file and depth image across stiffness "
        f"x0.5 / x1 / x2 (Ecoflex 00-30) and skin offset -3 / 0 / +3 mm. Force limit {cfg['force_limit']:g} N; contact "
        f"controller {cfg['contact_stiffness']:g} N/m along the finger axis, clipped at {cfg['contact_force_saturation']:g} N. "
        + (f"Machine: {machine}." if machine else ""),
        "",
    ]
    for name, title in (("sweep", "Sweep (the planner's 3 mm indentation)"),
                        ("shifted", f"Shifted sweep: offsets + {1000 * o['shift']:.0f} mm (a deeper planned indentation)")):
        if name not in res:
            continue
        r = res[name]
        lines += [f"## {title}", "",
                  f"- exams passing every case: {_ci(r['pass_share'])} (share, Wilson 95 % CI)",
                  f"- worst patch force per exam: median {_ci(r['worst_force_median'])} N, max {r['worst_force_max']:.2f} N; "
                  f"within {cfg['force_limit']:g} N: {_ci(r['within_limit'])}",
                  f"- sweep time per exam (9 cases, {o['threads']} threads): wall {r['wall_s_median']:.1f} s, CPU {r['cpu_s_median']:.1f} s (medians)",
                  "",
                  "| case | worst peak force N | median peak N | exams passing | least wedge contact share: min | median | failed rules |",
                  "|---|---|---|---|---|---|---|"]
        for k, c in r["cases"].items():
            lines.append(f"| {k} | {c['worst_force']:.2f} | {c['median_force']:.2f} | {c['passed']}/{c['n']} | "
                         f"{c['min_wedge_contact_share']:.2f} | {c.get('median_wedge_contact_share', float('nan')):.2f} | "
                         f"{', '.join(c['failed_rules']) or '-'} |")
        lines += ["", "Least wedge contact share: per exam, the share of its least-touching wedge's time with the patch "
                  "on the skin (force above the contact threshold); min and median over the exams. The rules bound force "
                  "and contact, not coverage: a case passes however little a wedge touches, and under about 0.9 that "
                  "wedge palpates only part of its path.", ""]
    if "nominal_wall_s" in res:
        tm = res["times"]
        lines += [f"## Time of one rehearsal (nominal case; plans {res['plan_duration_s'][0]:.0f} s median, "
                  f"{res['plan_duration_s'][1]:.0f} s max)", ""]
        if "cli_cpu_s" in tm:
            lines += [f"- `deepmp-edge rehearse PLAN --depth DEPTH`, a fresh process as a user runs it (start-up, "
                      f"imports, plan file, scene, simulation, report): CPU {_spread_text(tm['cli_cpu_s'])}; wall "
                      f"{_spread_text(tm['cli_wall_s'])}; exit codes {tm['cli_exit_codes']}"]
        lines += [f"- in process (`rehearse_plan` from the plan file, imports warm): CPU {_spread_text(tm['nominal_cpu_s'])}; "
                  f"wall {_spread_text(tm['nominal_wall_s'])}", ""]
    if res["planner_refusals"]:
        lines += ["Exams refused by the planner (not rehearsed):", ""] + [f"- {r}" for r in res["planner_refusals"]] + [""]
    lines += ["Per exam: " + ", ".join(
        f"#{r['index']} {r.get('wedges', 0)}w " + (f"{r['sweep']['worst_patch_force']:.1f} N{'' if r['sweep']['all_passed'] else ' FAIL'}"
                                                  if "sweep" in r else "refused")
        for r in res["per_exam"]), ""]
    return "\n".join(lines)
