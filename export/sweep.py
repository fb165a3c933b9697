"""Training sweeps (models x splits x seeds): on a local process pool, or on a Ray cluster.

:func:`plan_sweep` lists the jobs (:class:`SweepJob`, one zoo build each, into its own run zoo and
checkpoint folder); :func:`run_sweep` runs them with ONE function, :func:`run_job`, either in a
local :class:`concurrent.futures.ProcessPoolExecutor` or, when a Ray address is given, as Ray
tasks (``ray`` is the optional extra ``ray``; it is imported only then). Both paths hand the same
job to the same function and return its results in job order, so a lab moves a sweep to a
cluster by adding ``--ray ADDRESS`` and nothing else. Each result is the job's
:func:`deepmp_edge.export.seed_sweep.sweep_entry` plus its identity; :func:`best_runs` picks the
committed run of each (model, split) by validation loss only.

Command line (``deepmp_edge.cli.sweep``, which prepares the dataset once)::

    deepmp-edge sweep --task rtp --models cnn_residual,cnn --seeds 0,1,2 --split-seed 0 \\
        --out runs/sweep [--workers 2] [--ray ADDRESS] [--arch keypoint ...]
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, Sequence

from deepmp_edge.export.prepare import TaskData
from deepmp_edge.export.seed_sweep import sweep_entry
from deepmp_edge.export.zoo_build import BuildOptions, build

__all__ = ["SweepJob", "plan_sweep", "run_job", "describe_job", "run_sweep", "best_runs"]


@dataclass(frozen=True)
class SweepJob:
    """One zoo build of a sweep.

    Attributes
    ----------
    model, task, split : str
    seed : int (the head's initialisation and batches)
    data : str, the dataset folder
    run_dir : str, the job's folder (``zoo/`` and ``checkpoints/`` inside)
    options : dict, further :class:`deepmp_edge.export.zoo_build.BuildOptions` fields (split_seed, epochs, loss, arch ...)
    prepared_cache : str or None, a pickle of the prepared :class:`TaskData` (written by :func:`run_sweep`
        for a local pool; a job without it, or where it is not readable, prepares the dataset itself)
    seed_checkpoints : str or None, a folder whose ``ae-<task>.pt`` is copied into the job's checkpoints
        first (a frozen autoencoder shared by the sweep; reused only when its key matches)
    """

    model: str
    task: str
    split: str
    seed: int
    data: str
    run_dir: str
    options: dict = field(default_factory=dict)
    prepared_cache: str | None = None
    seed_checkpoints: str | None = None

    @property
    def name(self) -> str:
        return f"{self.model}-{self.task}-{self.split}-s{self.seed}"


def plan_sweep(models: Sequence[str], task: str, splits: Sequence[str], seeds: Sequence[int], data: str | Path, out: str | Path,
               options: dict | None = None, seed_checkpoints: str | Path | None = None) -> list[SweepJob]:
    """Every (model, split, seed) job, in that nesting order, each in ``out/<model>-<task>-<split>-s<seed>``."""
    jobs = []
    for model in models:
        for split in splits:
            for seed in seeds:
                job = SweepJob(model, task, split, int(seed), str(data), "", dict(options or {}), None,
                               None if seed_checkpoints is None else str(seed_checkpoints))
                jobs.append(replace(job, run_dir=str(Path(out) / job.name)))
    return jobs


def _prepared(job: SweepJob) -> TaskData:
    if not job.prepared_cache or not Path(job.prepared_cache).is_file():
        raise FileNotFoundError(f"{job.name}: no prepared dataset at {job.prepared_cache!r} (run_sweep writes it; "
                                "on a cluster the sweep folder must be on a file system the workers share)")
    with open(job.prepared_cache, "rb") as fh:
        return pickle.load(fh)


def run_job(job: SweepJob) -> dict:
    """Build ``job`` into its run folder; its sweep entry plus the job's identity (JSON-able)."""
    run = Path(job.run_dir)
    ck = run / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    if job.seed_checkpoints:
        src = Path(job.seed_checkpoints) / f"ae-{job.task}.pt"
        if src.is_file() and not (ck / src.name).is_file():
            shutil.copyfile(src, ck / src.name)
    opts = {k: v for k, v in job.options.items() if k != "target_encoding"}
    progress = run / "progress.tsv"  # one line per epoch: network, epoch, train loss, val loss, best val, seconds
    progress.write_text("network\tepoch\ttrain\tval\tbest_val\tseconds\n")

    def on_epoch(label: str, rep) -> None:  # noqa: ANN001 (export.train.EpochReport)
        with open(progress, "a") as fh:
            fh.write(f"{label}\t{rep.epoch}\t{rep.train_loss:.5g}\t{rep.val_loss:.5g}\t{rep.best_val:.5g}\t{rep.elapsed_s:.1f}\n")

    card = build(job.model, _prepared(job), BuildOptions(seed=job.seed, split=job.split, **opts), zoo_dir=run / "zoo", checkpoint_dir=ck,
                 on_epoch=on_epoch)
    entry = sweep_entry(card, run.name)
    entry.update({"model": job.model, "task": job.task, "split": job.split, "zoo": str(run / "zoo"),
                  "test_ed_p50_mm": card["metrics"]["overall"].get("ed_p50_mm")})
    (run / "result.json").write_text(json.dumps(entry, indent=1))
    return entry


def describe_job(job: SweepJob) -> dict:
    """What :func:`run_job` would build, without training (``--dry-run``; also the sweep tests' job
    function: a pure function of the job, so every executor must return the same list)."""
    return {"run": job.name, "model": job.model, "task": job.task, "split": job.split, "seed": job.seed,
            "run_dir": job.run_dir, "options": dict(sorted(job.options.items())), "pid": os.getpid()}


def _ray_map(fn: Callable[[SweepJob], dict], jobs: list[SweepJob], address: str, cpus_per_job: int) -> list[dict]:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--ray needs the optional extra: pip install 'deepmp-edge[ray]'") from exc
    ray.init(address=address, ignore_reinit_error=True)
    remote = ray.remote(num_cpus=cpus_per_job)(fn)
    return list(ray.get([remote.remote(j) for j in jobs]))


def run_sweep(jobs: Sequence[SweepJob], ray_address: str | None = None, workers: int = 2,
              fn: Callable[[SweepJob], dict] = run_job, prepared=None, cpus_per_job: int = 1) -> list[dict]:  # noqa: ANN001
    """Run every job with ``fn`` (default :func:`run_job`); results in job order.

    Without ``ray_address`` a local process pool of ``workers`` (spawned processes); with it, one
    Ray task per job (``num_cpus=cpus_per_job``) on the cluster at that address. ``prepared`` (the
    TaskData every job trains on) is pickled once into the sweep folder and each job reads it there.
    """
    jobs = list(jobs)
    if not jobs:
        return []
    if prepared is not None:
        cache = Path(jobs[0].run_dir).parent / f".prepared-{jobs[0].task}.pkl"
        cache.parent.mkdir(parents=True, exist_ok=True)
        with open(cache, "wb") as fh:
            pickle.dump(prepared, fh)
        jobs = [replace(j, prepared_cache=str(cache)) for j in jobs]
    if ray_address:
        return _ray_map(fn, jobs, ray_address, cpus_per_job)
    if workers <= 1:
        return [fn(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
        return list(pool.map(fn, jobs))


def best_runs(results: Sequence[dict]) -> dict[str, dict]:
    """The committed run of each (model, task, split): the lowest validation loss (never test).

    Raises
    ------
    ValueError
        Runs of one (model, task, split) with different split seeds or losses (incomparable).
    """
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(f"{r['model']}-{r['task']}-{r['split']}", []).append(r)
    best = {}
    for key, rs in groups.items():
        if len({(r["split_seed"], r["loss"]) for r in rs}) != 1:
            raise ValueError(f"{key}: the runs differ in split seed or loss; validation losses are not comparable")
        best[key] = min(rs, key=lambda r: r["best_val_rmse"])
    return best
