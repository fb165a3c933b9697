"""Training sweeps (issue 11): one job function, run serially, on a local process pool, or as Ray
tasks (a fake ``ray`` module here: the extra is optional), with the same results in job order."""

from __future__ import annotations

import os
import sys
import types

import pytest

from deepmp_edge.export import sweep


def _jobs(tmp_path):
    return sweep.plan_sweep(["cnn_residual", "cnn"], "rtp", ["random"], [0, 1, 2], "data/rtp-rgbd", tmp_path / "s",
                            {"split_seed": 0, "loss": "task"})


def _strip(results):
    return [{k: v for k, v in r.items() if k != "pid"} for r in results]


def test_plan_lists_models_x_splits_x_seeds_each_in_its_own_folder(tmp_path):
    jobs = _jobs(tmp_path)
    assert [j.name for j in jobs] == [f"{m}-rtp-random-s{s}" for m in ("cnn_residual", "cnn") for s in (0, 1, 2)]
    assert len({j.run_dir for j in jobs}) == 6 and all(j.options["split_seed"] == 0 for j in jobs)


def test_process_pool_and_serial_paths_give_the_same_results_in_job_order(tmp_path):
    jobs = _jobs(tmp_path)
    serial = sweep.run_sweep(jobs, workers=1, fn=sweep.describe_job)
    pooled = sweep.run_sweep(jobs, workers=2, fn=sweep.describe_job)
    assert _strip(pooled) == _strip(serial)
    assert [r["run"] for r in pooled] == [j.name for j in jobs]
    assert {r["pid"] for r in serial} == {os.getpid()}
    assert os.getpid() not in {r["pid"] for r in pooled}  # really in worker processes


def test_ray_path_submits_every_job_to_the_cluster_with_the_same_function(tmp_path, monkeypatch):
    calls = {}

    class _Remote:
        def __init__(self, fn, num_cpus):
            self.fn, calls["num_cpus"] = fn, num_cpus

        def remote(self, job):
            calls.setdefault("submitted", []).append(job.name)
            return ("ref", self.fn(job))

    fake = types.ModuleType("ray")
    fake.init = lambda address=None, **kw: calls.update(address=address)
    fake.remote = lambda num_cpus=1: (lambda fn: _Remote(fn, num_cpus))
    fake.get = lambda refs: [r[1] for r in refs]
    monkeypatch.setitem(sys.modules, "ray", fake)
    jobs = _jobs(tmp_path)
    out = sweep.run_sweep(jobs, ray_address="ray://head:10001", fn=sweep.describe_job, cpus_per_job=2)
    assert calls["address"] == "ray://head:10001" and calls["num_cpus"] == 2
    assert calls["submitted"] == [j.name for j in jobs]
    assert _strip(out) == _strip(sweep.run_sweep(jobs, workers=1, fn=sweep.describe_job))


def test_ray_path_without_the_extra_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(RuntimeError, match=r"deepmp-edge\[ray\]"):
        sweep.run_sweep(_jobs(tmp_path), ray_address="auto", fn=sweep.describe_job)


def test_best_run_is_chosen_by_validation_never_by_test():
    base = {"model": "cnn", "task": "rtp", "split": "random", "split_seed": 0, "loss": "task"}
    rs = [dict(base, run="a", best_val_rmse=2.0, test_ave_ed_mm=5.0), dict(base, run="b", best_val_rmse=1.0, test_ave_ed_mm=9.0)]
    assert sweep.best_runs(rs)["cnn-rtp-random"]["run"] == "b"
    with pytest.raises(ValueError, match="not comparable"):
        sweep.best_runs(rs + [dict(base, run="c", best_val_rmse=0.5, split_seed=1)])


def test_dry_run_cli_lists_the_jobs(tmp_path):
    from typer.testing import CliRunner

    from deepmp_edge.cli import app

    res = CliRunner().invoke(app, ["sweep", "--task", "rtp", "-m", "cnn", "--seeds", "0,1", "--out", str(tmp_path), "--workers", "1", "--dry-run"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 2 and '"cnn-rtp-random-s1"' in lines[1]
    bad = CliRunner().invoke(app, ["sweep", "--task", "rtp", "-m", "pointnet,nope", "--dry-run"])
    assert bad.exit_code == 2 and "nope" in bad.output
