"""``deepmp-edge rehearse``: execute a plan in MuJoCo against a soft phantom (:mod:`deepmp_edge.rehearsal`).

Needs the ``sim`` extra (mujoco); without it the command exits 2 saying how to install it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli.bench import bench_app
from deepmp_edge.io.files import jsonable


def register(app: typer.Typer) -> None:
    app.command("rehearse")(rehearse_cmd)
    bench_app.command("rehearsal")(bench_rehearsal_cmd)


def _lines(report) -> list[str]:
    sc = report.scene
    lines = [
        f"rehearsal: {'PASSED' if report.passed else 'REFUSED'}  (silicone {sc.get('stiffness')}, "
        f"patch spring {sc.get('patch_stiffness_n_per_m', 0) / 1000:.2f} N/mm, skin offset "
        f"{1000 * sc.get('skin_offset_m', 0):+.1f} mm, {sc.get('wall_s', 0):.2f} s)",
        f"  contact mode: {sc.get('contact_mode_s', 0):.1f} s, {report.config['contact_stiffness']:g} N/m along the finger axis, "
        f"clipped at {report.config['contact_force_saturation']:g} N",
        "  seg task      peak N  mean N  contact  indent mm  yield mm  q err rad  patch err mm  torque %  other contacts",
    ]
    for s in report.segments:
        others = ", ".join(f"{o['body']}/{o['with']}" for o in s["other_contacts"]) or "-"
        lines.append(
            f"  {s['index']:>3} {s['task']:<9} {s['peak_patch_force']:>6.2f}  {s['mean_patch_force']:>6.2f}  "
            f"{100 * s['contact_share']:>6.0f}%  {1000 * s['peak_indentation']:>9.1f}  {1000 * s['peak_yield']:>8.1f}  "
            f"{s['tracking_joint']:>9.4f}  {1000 * s['tracking_patch']:>12.2f}  {100 * s['peak_torque_fraction']:>8.0f}  {others}"
        )
    for c in report.checks:
        lines.append(f"  {'ok  ' if c['passed'] else 'FAIL'} {c['rule']:<14} {c['detail']}")
    if report.sweep:
        sw = report.sweep
        wc = sw["worst_case"]
        lines.append(
            f"  sweep: {len(sw['cases'])} cases, worst patch force {sw['worst_patch_force']:.2f} N at stiffness "
            f"x{wc['stiffness_factor']:g}, skin offset {1000 * wc['skin_offset_m']:+.0f} mm; "
            f"{'every case passes' if sw['all_passed'] else 'NOT every case passes'} ({sw['wall_s']:.2f} s)"
        )
        lines.append("    stiffness  skin     peak N  wedge contact (least)  verdict")
        for c in sw["cases"]:
            share = c.get("min_wedge_contact_share", float("nan"))
            lines.append(f"    x{c['stiffness_factor']:<8g} {1000 * c['skin_offset_m']:+4.0f} mm  {c['peak_patch_force']:6.2f}  "
                         f"{'-' if share != share else f'{100 * share:.0f} %':>21}  "
                         f"{'ok' if c['passed'] else 'FAIL ' + ','.join(c['failed'])}")
        lines += _contact_note(sw["cases"])
    return lines


#: Below this share of a wedge's time in contact a sweep case is named under the table: the
#: rules pass (no force, no collision), but that wedge would palpate only part of its path.
CONTACT_NOTE = 0.9


def _contact_note(cases: list[dict]) -> list[str]:
    """A note when a sweep case's least-touching wedge is under :data:`CONTACT_NOTE` of its time."""
    low = [c for c in cases if c.get("min_wedge_contact_share", 1.0) < CONTACT_NOTE]
    if not low:
        return []
    worst = min(low, key=lambda c: c["min_wedge_contact_share"])
    return [f"  note: in {len(low)} of {len(cases)} sweep cases a wedge touches the skin less than "
            f"{100 * CONTACT_NOTE:.0f} % of its time (least {100 * worst['min_wedge_contact_share']:.0f} % at stiffness "
            f"x{worst['stiffness_factor']:g}, skin {1000 * worst['skin_offset_m']:+.0f} mm; per case above). The rules "
            f"pass: they bound force and contact, not coverage; there the wedges palpate only part of their path"]


def rehearse_cmd(
    plan: Path = typer.Argument(..., help="Plan file written by 'deepmp-edge plan' (JSON)."),
    depth: Path = typer.Option(..., "--depth", help="Depth image the plan was made from (.npy, read as 'plan' reads it)."),
    stiffness: Optional[str] = typer.Option(
        None, "--stiffness", help="Phantom silicone: ecoflex-0010, ecoflex-0030 (default), ecoflex-0050, dragonskin-10, "
                                  "dragonskin-20, dragonskin-30, or a Young's modulus in kPa."),
    skin_offset: float = typer.Option(0.0, "--skin-offset", help="The skin this many mm higher (negative: lower) than the depth says."),
    sweep: bool = typer.Option(False, "--sweep", help="Also rehearse stiffness x0.5/x1/x2 and skin offset -3/0/+3 mm; every case must pass."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the full report (JSON: per-segment numbers, force profiles, config)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the force figure (PNG): force over time, along each wedge path, per sweep case."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Rehearse a plan in a physics simulator (MuJoCo) before the robot executes it.

    The table, the phantom from the depth image with the silicone's compliance under the patch, and the Panda tracking the 1 kHz plan with a Franka-like joint impedance controller within its torque limits. Per segment: patch force (peak, mean, along each wedge path), other links' contacts, tracking error, torque.

    Example: deepmp-edge rehearse plan.json --depth depth.npy --sweep

    Exit codes: 0 every rule passed; 2 bad input (or mujoco, the sim extra, not installed); 3 refused: a rule (patch_force, other_contact, tracking, torque) was violated, named on stderr.
    """  # noqa: E501 (one line per paragraph: the help text is wrapped by the terminal)
    from deepmp_edge.rehearsal import rehearse_plan

    report = rehearse_plan(plan, depth, stiffness=stiffness, skin_offset=skin_offset / 1000.0, sweep=sweep,
                           raise_on_fail=False)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(jsonable(report.to_dict()), allow_nan=False, indent=1))
    if plot is not None:
        from deepmp_edge.rehearsal.plot import plot_rehearsal

        plot.parent.mkdir(parents=True, exist_ok=True)
        plot_rehearsal(plot, report, title=plan.name)
    if as_json:
        typer.echo(json.dumps(report.to_dict()))
    else:
        for line in _lines(report):
            typer.echo(line)
    report.raise_if_failed()


def bench_rehearsal_cmd(
    seed: int = typer.Option(41017, "--seed", help="Seed of the fresh exam scenes (default 41017; never a development seed)."),
    exams: int = typer.Option(20, "--exams", min=1, help="Exam scenes (default 20)."),
    shift: float = typer.Option(0.0, "--shift", help="Also sweep with every skin offset shifted by this many mm (a deeper planned indentation)."),
    threads: int = typer.Option(2, "--threads", min=1, help="Sweep cases simulated in parallel (default 2)."),
    workdir: Path = typer.Option(Path("out/rehearsal-bench"), "--workdir", help="Where the plan files and depth images are kept."),
    out: Path = typer.Option(Path("benchmarks/results"), "--out", help="Results folder for rehearsal.md and rehearsal.json."),
    cli_timing: bool = typer.Option(True, "--cli-timing/--no-cli-timing",
                                    help="Also time 'deepmp-edge rehearse' cold, in a fresh process, on every exam."),
) -> None:
    """The robustness sweep on held-out exams: worst patch force per exam and case, pass share (Wilson 95 % CI), rehearsal time.

    Example: deepmp-edge bench rehearsal --exams 20 --seed 41017 --shift 5

    Needs the 'sim' extra (mujoco). Exit codes: 0 ok; 2 bad input or mujoco not installed.
    """  # noqa: E501
    from deepmp_edge.bench.machine import describe
    from deepmp_edge.bench.tables import write_results
    from deepmp_edge.rehearsal.heldout import HeldoutOptions, heldout_markdown, run_heldout
    from deepmp_edge.rehearsal.model import require_mujoco

    require_mujoco()
    opts = HeldoutOptions(seed=seed, exams=exams, threads=threads, shift=shift / 1000.0, workdir=str(workdir),
                          cli_timing=cli_timing)
    res = run_heldout(opts, log=lambda m: typer.echo(m, err=True))
    machine = describe(measure_peak=False)
    res["machine"] = machine
    md = heldout_markdown(res, f"{machine.get('cpu', '')}, {machine.get('usable_cores', '?')} usable cores")
    typer.echo(md)
    paths = write_results(out, "rehearsal", md, res)
    typer.echo(f"wrote {paths[0]} and {paths[1]}", err=True)
