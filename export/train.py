"""One seeded training loop for every network of the zoo: Adam, minibatches, early stopping.

The loop is generic over a ``loss_fn(module, batch) -> scalar tensor`` and dictionaries of
tensors sharing their first (sample) axis, so the autoencoder and every head share it. The best
validation state is restored at the end.
"""

from __future__ import annotations

import copy
import random
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import numpy as np
import torch
from torch import nn

__all__ = ["TrainConfig", "EpochReport", "TrainResult", "seed_everything", "train", "evaluate"]

Batch = dict[str, torch.Tensor]


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (the paper: Adam, lr 1e-3, batch 32, 150 / 200 epochs, early stopping).

    Attributes
    ----------
    epochs : int
        Maximum number of epochs.
    batch : int
    lr : float
    weight_decay : float
        Adam's L2 penalty.
    patience : int
        Stop after this many epochs without a better validation loss.
    max_seconds : float or None
        Wall-time cap; training stops after the epoch that crosses it.
    seed : int
    threads : int
        torch.set_num_threads.
    eval_batch : int
        Batch size of the validation pass (one batch for the usual small validation sets, so
        the RMSE is exact).
    """

    epochs: int = 150
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    patience: int = 30
    max_seconds: float | None = None
    seed: int = 0
    threads: int = 2
    eval_batch: int = 256

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EpochReport:
    """Passed to the progress callback after every epoch."""

    epoch: int
    epochs: int
    train_loss: float
    val_loss: float
    best_val: float
    elapsed_s: float


@dataclass
class TrainResult:
    """Outcome of :func:`train` (the module itself holds the best weights afterwards)."""

    epochs_run: int
    best_epoch: int
    best_val: float
    wall_s: float
    stopped: str
    history: list[tuple[float, float]] = field(default_factory=list)


def seed_everything(seed: int, threads: int = 2) -> None:
    """Seed python, numpy and torch; fix the thread count."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)


def _batches(n: int, size: int, gen: torch.Generator | None) -> Iterable[torch.Tensor]:
    order = torch.randperm(n, generator=gen) if gen is not None else torch.arange(n)
    starts = list(range(0, n, size))
    if gen is not None and len(starts) > 1 and n - starts[-1] == 1:
        starts = starts[:-1]  # a batch of one breaks BatchNorm; its sample comes next epoch
    for s in starts:
        yield order[s : s + size]


def evaluate(module: nn.Module, loss_fn: Callable[[nn.Module, Batch], torch.Tensor], data: Batch, batch: int = 256) -> float:
    """Sample-weighted mean of ``loss_fn`` over ``data`` in eval mode (no gradients).

    For the RMSE losses this is the mean of per-batch RMSEs weighted by batch size; with one
    batch (``len(data) <= batch``) it is the exact RMSE.
    """
    n = len(next(iter(data.values())))
    module.eval()
    total = 0.0
    with torch.no_grad():
        for idx in _batches(n, batch, None):
            total += float(loss_fn(module, {k: v[idx] for k, v in data.items()})) * len(idx)
    return total / n


def train(
    module: nn.Module,
    loss_fn: Callable[[nn.Module, Batch], torch.Tensor],
    train_data: Batch,
    val_data: Batch,
    cfg: TrainConfig,
    on_epoch: Callable[[EpochReport], None] | None = None,
    parameters: Iterable[nn.Parameter] | None = None,
) -> TrainResult:
    """Train ``module`` with Adam and early stopping on ``val_data``; restore the best state.

    Parameters
    ----------
    module : nn.Module
    loss_fn : callable (module, batch dict) -> scalar tensor
    train_data, val_data : dict of tensors, first axis = sample
    cfg : TrainConfig
    on_epoch : callable, optional
        Progress callback.
    parameters : iterable of parameters, optional
        What Adam updates (default: every parameter that requires a gradient).
    """
    seed_everything(cfg.seed, cfg.threads)
    gen = torch.Generator().manual_seed(cfg.seed)
    params = [p for p in (parameters if parameters is not None else module.parameters()) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(next(iter(train_data.values())))
    t0 = time.perf_counter()
    best_val, best_epoch, best_state = float("inf"), 0, copy.deepcopy(module.state_dict())
    history: list[tuple[float, float]] = []
    stopped = "epochs"
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        module.train()
        total, count = 0.0, 0
        for idx in _batches(n, cfg.batch, gen):
            loss = loss_fn(module, {k: v[idx] for k, v in train_data.items()})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        val = evaluate(module, loss_fn, val_data, cfg.eval_batch)
        history.append((total / max(count, 1), val))
        if val < best_val:
            best_val, best_epoch, best_state = val, epoch, copy.deepcopy(module.state_dict())
        elapsed = time.perf_counter() - t0
        if on_epoch is not None:
            on_epoch(EpochReport(epoch, cfg.epochs, total / max(count, 1), val, best_val, elapsed))
        if epoch - best_epoch >= cfg.patience:
            stopped = "early stopping"
            break
        if cfg.max_seconds is not None and elapsed >= cfg.max_seconds:
            stopped = "time cap"
            break
    module.load_state_dict(best_state)
    module.eval()
    return TrainResult(epoch, best_epoch, best_val, time.perf_counter() - t0, stopped, history)
