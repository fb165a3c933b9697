"""``deepmp-edge bench accuracy`` and ``deepmp-edge bench latency``: thin layers over
:mod:`deepmp_edge.bench`. Both print their Markdown tables and write ``accuracy.{md,json}`` /
``latency.{md,json}`` into ``--out`` (default ``benchmarks/results``; ``out/bench`` with
``--quick``, so a CI run never overwrites the committed full results).

Each command imports its benchmark inside its function: the benchmark stacks (simulator,
baselines: about 150 ms) stay off the cold start of every other command.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli.common import EXIT_BAD_INPUT, EXIT_REFUSED, fail
from deepmp_edge.core.errors import InputError
from deepmp_edge.io.zoo import ZOO_DIR, TamperedModelError, UntrustedZooError, ZooError

__all__ = ["register"]

bench_app = typer.Typer(help="Benchmarks: the paper's accuracy tables beside ours, and CPU latency.", no_args_is_help=True)

FULL_OUT = Path("benchmarks/results")
QUICK_OUT = Path("out/bench")


def _out(out: Optional[Path], quick: bool) -> Path:
    return out if out is not None else (QUICK_OUT if quick else FULL_OUT)


def _log(msg: str) -> None:
    typer.echo(msg, err=True)


@contextmanager
def _zoo_errors():
    """A bad dataset or zoo exits 2, an untrusted or tampered zoo 3 (one line)."""
    try:
        yield
    except (InputError, ZooError) as exc:
        raise fail(str(exc), EXIT_REFUSED if isinstance(exc, (UntrustedZooError, TamperedModelError)) else EXIT_BAD_INPUT)


def _publish(name: str, res: dict, machine: dict, md: str, out: Optional[Path], quick: bool) -> None:
    """Print the Markdown and write ``name.{md,json}`` (the machine recorded in the JSON)."""
    from deepmp_edge.bench.tables import write_results

    res["machine"] = machine
    typer.echo(md)
    paths = write_results(_out(out, quick), name, md, res)
    _log(f"wrote {paths[0]} and {paths[1]}")


@bench_app.command("accuracy")
def accuracy(
    quick: bool = typer.Option(False, "--quick", help="CI mode: 8 test samples per split, 2 models (cnn_residual-rtp, cnn-wpp), results to out/bench."),
    out: Optional[Path] = typer.Option(None, "--out", help="Results folder for accuracy.md and accuracy.json (default: benchmarks/results; out/bench with --quick)."),
    zoo: Optional[Path] = typer.Option(None, "--zoo", help="Zoo folder (default: $DEEPMP_EDGE_ZOO or the committed zoo); its signature is checked ($DEEPMP_EDGE_ZOO_KEY)."),
    data: Path = typer.Option(Path("data"), "--data", help="Folder holding rtp-rgbd/ and wpp/ (default: data; generated there at paper size when absent)."),
    no_safety: bool = typer.Option(False, "--no-safety", help="Skip the safety stage (default: every prediction also goes through it, and its acceptance is reported)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="onnxruntime intra-op threads (default: onnxruntime's choice)."),
    safety_samples: int = typer.Option(48, "--safety-samples", min=0, help="Test samples per split and method through the safety stage (evenly spread; default 48; 0: all)."),
    ood_frames: int = typer.Option(6, "--ood-frames", min=0, help="Non-phantom frames per kind and look for the OOD gates (default 6)."),
    floor_samples: int = typer.Option(24, "--floor-samples", min=0, help="Test scenes re-demonstrated for the noise floor (default 24)."),
    shift_rtp: int = typer.Option(48, "--shift-rtp", min=0, help="Held-out-domain RTP scenes (generated when data/shift/rtp-rgbd is absent; default 48)."),
    shift_wpp: int = typer.Option(56, "--shift-wpp", min=0, help="Held-out-domain WPP samples (default 56)."),
    shift_data: Optional[Path] = typer.Option(None, "--shift-data", help="Folder with the held-out-domain rtp-rgbd/ and wpp/ (default: DATA/shift; generated there when absent). Several folders joined with ':' are pooled (each shift set carries one systematic camera calibration error)."),
    wpp_splits: str = typer.Option("WPP9,WPP4", "--wpp-splits", help="The paper's WPP experiments to tabulate, comma-separated (default WPP9,WPP4)."),
) -> None:
    """Table 1 (RTP-RGBD) and Table 2 (WPP9, WPP4) beside the paper, baselines, safety acceptance.

    AveMSE in rad^2, AveED (end-point distance) in mm, on the held-out test splits.

    Example: deepmp-edge bench accuracy --quick --data data

    An unsigned, untrusted or tampered zoo is not used: its models are reported missing, with the reason in the notes (the baselines still run).

    Exit codes: 0 ok; 2 bad input (unreadable dataset or zoo).
    """
    from deepmp_edge.bench.accuracy import AccuracyOptions, run_accuracy
    from deepmp_edge.bench.accuracy_report import accuracy_markdown
    from deepmp_edge.bench.machine import describe

    opts = AccuracyOptions(quick=quick, with_safety=not no_safety, threads=threads,
                           safety_samples=None if safety_samples == 0 else safety_samples, ood_frames=ood_frames,
                           floor_samples=floor_samples, shift_samples={"rtp": shift_rtp, "wpp": shift_wpp},
                           wpp_experiments=tuple(w.strip() for w in wpp_splits.split(",") if w.strip()),
                           shift_root=None if shift_data is None else str(shift_data))
    with _zoo_errors():
        res = run_accuracy(zoo or ZOO_DIR, data, opts, log=_log)
    machine = describe(measure_peak=False)
    _publish("accuracy", res, machine, accuracy_markdown(res, machine), out, quick)


@bench_app.command("latency")
def latency(
    quick: bool = typer.Option(False, "--quick", help="CI mode: 20 runs, 2 models, one cold run, results to out/bench."),
    out: Optional[Path] = typer.Option(None, "--out", help="Results folder for latency.md and latency.json (default: benchmarks/results; out/bench with --quick)."),
    zoo: Optional[Path] = typer.Option(None, "--zoo", help="Zoo folder (default: $DEEPMP_EDGE_ZOO or the committed zoo); its signature is checked ($DEEPMP_EDGE_ZOO_KEY)."),
    torch: Optional[bool] = typer.Option(None, "--torch/--no-torch", help="Compare with torch eager (default: when torch is installed)."),
    checkpoints: Optional[Path] = typer.Option(None, "--checkpoints", help="Torch checkpoints of the zoo (default: checkpoints/)."),
    runs: int = typer.Option(200, "--runs", min=1, help="Timed calls per measurement (default: 200)."),
) -> None:
    """onnxruntime vs torch eager, int8, safety stage, warm and cold planning, FLOP floor.

    Times in ms (median and spread over --runs calls), memory in MiB. Numbers are printed and written, never asserted.

    Example: deepmp-edge bench latency --quick --no-torch

    An unsigned, untrusted or tampered zoo is not used: its models are reported missing, with the reason in the notes.

    Exit codes: 0 ok; 2 bad input.
    """
    from deepmp_edge.bench.latency import run_latency
    from deepmp_edge.bench.latency_markdown import latency_markdown
    from deepmp_edge.bench.latency_options import LatencyOptions
    from deepmp_edge.bench.machine import describe

    machine = describe(measure_peak=True)
    opts = LatencyOptions(quick=quick, torch=torch, checkpoint_dir=None if checkpoints is None else str(checkpoints), runs=runs)
    with _zoo_errors():
        res = run_latency(zoo or ZOO_DIR, opts, log=_log, peak_gflops=machine["matmul_gflops"])
    _publish("latency", res, machine, latency_markdown(res, machine), out, quick)


@bench_app.command("task")
def task(
    quick: bool = typer.Option(False, "--quick", help="CI mode: 6 reach scenes and 1 exam, results to out/bench."),
    out: Optional[Path] = typer.Option(None, "--out", help="Results folder for task.md and task.json (default: benchmarks/results; out/bench with --quick)."),
    seed: int = typer.Option(2026, "--seed", help="Seed of the fresh scenes (default 2026; never a development seed)."),
    rtp: int = typer.Option(40, "--rtp", min=1, help="Reach scenes (default 40)."),
    exams: int = typer.Option(10, "--exams", min=0, help="Full examinations on the WPP configurations I-IV (default 10)."),
    reach_exams: int = typer.Option(10, "--reach-exams", min=0, help="Full examinations on reach scenes, the phantom anywhere in the regions A-D (default 10)."),
    model: str = typer.Option("cnn_residual", "--model", help="Zoo model (default cnn_residual)."),
    domain: str = typer.Option("train", "--domain", help="Scenes: train (generator 2's training domain: phantom shapes and looks, camera jitter, depth artefacts, clutter), shift (the held-out domain) or nominal (the default phantom, nominal camera)."),
) -> None:
    """Task success on unseen scenes: does a safe plan reach the nipple and palpate each wedge?

    Measured against the simulator's true phantom: RTP end error (mm), wedges accepted, wedge end
    error (mm), share of each wedge in contact, exams with all seven wedges, skin coverage, exam
    planning time; conditioned plans beside the raw networks, each with a bootstrap 95% CI.

    Example: deepmp-edge bench task --rtp 40 --exams 10 --reach-exams 10 --seed 2026
    """
    from deepmp_edge.bench.machine import describe
    from deepmp_edge.bench.task import DOMAIN_NAMES, TaskOptions, run_task, task_markdown

    if domain not in DOMAIN_NAMES:
        raise fail(f"--domain: expected one of {', '.join(DOMAIN_NAMES)}, got {domain!r}", EXIT_BAD_INPUT)
    opts = TaskOptions(seed=seed, rtp=6 if quick else rtp, exams=1 if quick else exams,
                       reach_exams=0 if quick else reach_exams, model=model, domain=domain)
    with _zoo_errors():
        res = run_task(opts, log=_log)
    machine = describe(measure_peak=False)
    where = f"{machine.get('cpu', '')}, {machine.get('usable_cores', '?')} usable cores"
    _publish("task", res, machine, task_markdown(res, where), out, quick)


def register(app: typer.Typer) -> None:
    """Add the ``bench`` group to the ``deepmp-edge`` app."""
    app.add_typer(bench_app, name="bench")
