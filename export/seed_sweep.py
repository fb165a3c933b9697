"""A head-seed sweep's record in the committed card (rendered by :mod:`deepmp_edge.export.model_card`).

A sweep trains one (model, task) with several head seeds on one split and one frozen
autoencoder, each into its own run zoo; the committed model is the seed with the lowest
validation loss (:func:`best_by_validation`, never chosen by test), and its card carries every
seed's validation loss and test metrics (``training.seed_sweep``).
"""

from __future__ import annotations

from pathlib import Path

from deepmp_edge.io.zoo import load_manifest

__all__ = ["sweep_entry", "best_by_validation", "sweep_record"]


def sweep_entry(card: dict, run: str) -> dict:
    """One seed's line of the sweep, from that run's card."""
    t, m = card["training"], card["metrics"]["overall"]
    return {"seed": t["seed"], "split_seed": t.get("split_seed"), "best_val_rmse": t["best_val_rmse"],
            "test_ave_ed_mm": m["ave_ed_mm"], "test_ave_mse": m["ave_mse"], "epochs_run": t["epochs_run"],
            "best_epoch": t["best_epoch"], "stopped": t["stopped"], "run": run, "loss": t.get("loss_name", "joint")}


def best_by_validation(runs: list[Path], model_id: str) -> tuple[Path, list[dict]]:
    """The run zoo whose ``model_id`` has the lowest validation loss, and every run's entry.

    Raises
    ------
    ValueError
        When the runs differ in split seed or loss (their validation losses are not comparable).
    """
    entries = [sweep_entry(load_manifest(r, check_signature=False)["models"][model_id], Path(r).name) for r in runs]
    if len({(e["split_seed"], e["loss"]) for e in entries}) != 1:
        raise ValueError(f"{model_id}: the runs differ in split seed or loss; validation losses are not comparable")
    best = min(range(len(entries)), key=lambda i: entries[i]["best_val_rmse"])
    return Path(runs[best]), entries


def sweep_record(card: dict, entries: list[dict]) -> dict:
    """``card`` with ``training.seed_sweep`` set to ``entries`` (a new dict)."""
    out = dict(card)
    out["training"] = dict(card["training"], seed_sweep=list(entries))
    return out
