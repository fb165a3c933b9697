"""``deepmp-edge sweep``: a training sweep (models x splits x seeds) on a local process pool, or on
a Ray cluster with ``--ray ADDRESS`` (the optional extra ``ray``), through one job function
(:mod:`deepmp_edge.export.sweep`). The dataset is prepared once here and shared by every job; each
job builds one zoo into ``OUT/<model>-<task>-<split>-s<seed>/zoo``; ``OUT/sweep.json`` lists the
jobs, their validation and test figures, and the run of each (model, split) with the lowest
validation loss (the one to install; never chosen by test).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import typer

from deepmp_edge.cli.common import fail
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.io.zoo import TASK_DATASET as _DATASET
from deepmp_edge.io.zoo import TASK_MODELS as _MODELS

__all__ = ["sweep"]


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise fail(f"--seeds: expected comma-separated integers, got {text!r}") from None


def sweep(
    task: str = typer.Option("rtp", "--task", "-t", help="rtp or wpp."),
    models: str = typer.Option("cnn_residual", "--models", "-m", help="Comma-separated head names."),
    splits: str = typer.Option("random", "--splits", help="Comma-separated split names (random, WPP1 ... WPP10)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated head seeds."),
    split_seed: int = typer.Option(0, "--split-seed", help="Seed of the split and the autoencoder, shared by the sweep."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset folder (default data/rtp-rgbd or data/wpp)."),
    out: Path = typer.Option(Path("runs/sweep"), "--out", help="Sweep folder (on a shared file system with --ray)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Local process pool size (ignored with --ray)."),
    ray: Optional[str] = typer.Option(None, "--ray", metavar="ADDRESS", help="Run the jobs as Ray tasks on this cluster (pip install 'deepmp-edge[ray]')."),
    threads: int = typer.Option(1, "--threads", min=1, help="torch threads per job (and each Ray task's num_cpus)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="Maximum head epochs (default 150 rtp / 200 wpp)."),
    patience: int = typer.Option(30, "--patience", min=1, help="Early-stopping patience (epochs)."),
    minutes: float = typer.Option(0.0, "--minutes", min=0, help="Wall cap per head, minutes (0: none: train to the plateau)."),
    ae_epochs: int = typer.Option(60, "--ae-epochs", min=1),
    ae_minutes: float = typer.Option(0.0, "--ae-minutes", min=0),
    loss: str = typer.Option("task", "--loss", help="joint or task."),
    arch: str = typer.Option("paper", "--arch", help="paper, keypoint or endpoint (cnn heads; see zoo export --help)."),
    aux_keypoint: float = typer.Option(0.0, "--aux-keypoint", min=0),
    start_input: bool = typer.Option(False, "--start-input"),
    target_encoding: str = typer.Option("pixel", "--target-encoding"),
    seed_checkpoints: Optional[Path] = typer.Option(None, "--seed-checkpoints", help="Folder with a shared ae-<task>.pt to reuse (when its key matches)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List the jobs through the same executor; train nothing."),
) -> None:
    """Train models x splits x seeds; pick each (model, split)'s run by validation loss.

    Example: deepmp-edge sweep -t rtp -m cnn_residual,cnn --seeds 0,1,2 --out runs/sweep-rtp --workers 3
    """
    if task not in _MODELS:
        raise fail(f"--task: expected rtp or wpp, got {task!r}")
    names = [m.strip() for m in models.split(",") if m.strip()]
    bad = [m for m in names if m not in _MODELS[task]]
    if bad or not names:
        raise fail(f"--models: {', '.join(bad) or models!r} not trained for task {task} (have {', '.join(_MODELS[task])})")
    try:
        from deepmp_edge.export.prepare import prepare
        from deepmp_edge.export.sweep import best_runs, describe_job, plan_sweep, run_sweep
    except ImportError as exc:
        raise fail(f"sweep needs the training extra (pip install -e '.[train]'): {exc}")
    from deepmp_edge.sim import load_dataset

    data = data or Path("data") / _DATASET[task]
    options = {"split_seed": split_seed, "epochs": epochs, "patience": patience, "threads": threads,
               "head_seconds": 60 * minutes or None, "ae_seconds": 60 * ae_minutes or None, "ae_epochs": ae_epochs,
               "loss": loss, "arch": arch, "aux_keypoint": aux_keypoint, "start_input": start_input}
    jobs = plan_sweep(names, task, [s.strip() for s in splits.split(",") if s.strip()], _ints(seeds), str(data), out, options,
                      None if seed_checkpoints is None else str(seed_checkpoints))
    try:
        if dry_run:
            for r in run_sweep(jobs, ray, workers, fn=describe_job, cpus_per_job=threads):
                typer.echo(json.dumps({k: v for k, v in r.items() if k != "pid"}))
            return
        if not Path(data).is_dir():
            raise fail(f"--data: {data} is not a folder")
        cfg = ProMPConfig.for_task(task)
        prepared = prepare(load_dataset(Path(data), cfg), task, cfg, target_encoding=target_encoding if task == "wpp" else "pixel")
        results = run_sweep(jobs, ray, workers, prepared=prepared, cpus_per_job=threads)
    except RuntimeError as exc:  # --ray without the extra
        raise fail(str(exc))
    best = best_runs(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps({"jobs": [asdict(j) for j in jobs], "results": results, "best": best}, indent=1))
    for r in results:
        typer.echo(f"{r['run']}: val {r['best_val_rmse']:.4g}, test AveED {r['test_ave_ed_mm']:.1f} mm, "
                   f"{r['epochs_run']} epochs (best {r['best_epoch']}, {r['stopped']})")
    for key, r in best.items():
        typer.echo(f"best by validation {key}: {r['run']} ({r['zoo']})")
