"""Seeded train / validation / test splits of the datasets (numpy only).

``random``
    The paper's protocol: 15 % of the samples for test, 25 % of the rest for validation, drawn
    per group (region A-D or configuration I-IV) so every group is represented in each part.
``WPP1`` ... ``WPP10``
    The wedge-palpation experiments of the paper (docs/facts.md section 4), by path number 1-7:
    WPP1-4 hold whole paths out; WPP5-8 are WPP1-4 with the held-out paths split 50/50 between
    train and test; WPP9 splits all seven paths 50/50, WPP10 paths 1-5. Validation is again 25 %
    of the training part.

Every split is a pure function of (groups, paths, seed): the same call always gives the same
indices, and every model of a task trained with the same seed sees the same test set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Split", "SPLIT_NAMES", "WPP_PATHS", "random_split", "wpp_split", "make_split"]

#: (train paths, test paths, test paths split 50/50 between train and test)
WPP_PATHS: dict[str, tuple[tuple[int, ...], tuple[int, ...], bool]] = {
    "WPP1": ((1, 2, 3, 6, 7), (4, 5), False),
    "WPP2": ((1, 2, 5, 6, 7), (3, 4), False),
    "WPP3": ((1, 2, 5), (3, 4), False),
    "WPP4": ((1, 4, 5), (2, 3), False),
    "WPP5": ((1, 2, 3, 6, 7), (4, 5), True),
    "WPP6": ((1, 2, 5, 6, 7), (3, 4), True),
    "WPP7": ((1, 2, 5), (3, 4), True),
    "WPP8": ((1, 4, 5), (2, 3), True),
    "WPP9": ((), (1, 2, 3, 4, 5, 6, 7), True),
    "WPP10": ((), (1, 2, 3, 4, 5), True),
}
SPLIT_NAMES = ("random", *WPP_PATHS)


@dataclass(frozen=True)
class Split:
    """Index arrays into a dataset (sorted, disjoint).

    Attributes
    ----------
    name : str
    seed : int
    train, val, test : array of int
    """

    name: str
    seed: int
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray

    def sizes(self) -> dict[str, int]:
        return {"train": int(len(self.train)), "val": int(len(self.val)), "test": int(len(self.test))}

    def to_dict(self) -> dict:
        return {"name": self.name, "seed": self.seed, **self.sizes()}


def _stratified(keys: np.ndarray, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Split the positions 0..len(keys)-1 into (rest, part) taking ``fraction`` of every key value."""
    part: list[np.ndarray] = []
    for k in np.unique(keys):
        idx = np.flatnonzero(keys == k)
        idx = idx[rng.permutation(len(idx))]
        n = int(round(fraction * len(idx)))
        if len(idx) >= 2:
            n = min(max(n, 1), len(idx) - 1)  # at least one on each side
        part.append(idx[:n])
    chosen = np.sort(np.concatenate(part)) if part else np.array([], dtype=int)
    rest = np.setdiff1d(np.arange(len(keys)), chosen)
    return rest, chosen


def _check_groups(groups: np.ndarray) -> np.ndarray:
    g = np.asarray(groups)
    if g.ndim != 1 or len(g) < 3:
        raise ValueError(f"groups: expected a 1-D array of at least 3 labels, got shape {g.shape}")
    return g.astype(str)


def random_split(
    groups: np.ndarray, seed: int = 0, test_fraction: float = 0.15, val_fraction: float = 0.25
) -> Split:
    """The paper's 85/15 split with 25 % of training for validation, stratified by group.

    Parameters
    ----------
    groups : array of str, shape (B,)
        Region ('A'..'D') or configuration ('I'..'IV') of each sample.
    """
    g = _check_groups(groups)
    rng = np.random.default_rng([int(seed), 85])
    rest, test = _stratified(g, test_fraction, rng)
    tr, va = _stratified(g[rest], val_fraction, rng)
    return Split("random", int(seed), rest[tr], rest[va], test)


def wpp_split(name: str, paths: np.ndarray, groups: np.ndarray, seed: int = 0, val_fraction: float = 0.25) -> Split:
    """One of the paper's WPP1-WPP10 experiments.

    Parameters
    ----------
    name : str
        'WPP1' ... 'WPP10'.
    paths : array of int, shape (B,)
        Wedge path 1-7 of each sample.
    groups : array of str, shape (B,)
        Phantom configuration of each sample (the 50/50 splits are drawn per path and configuration).
    """
    if name not in WPP_PATHS:
        raise ValueError(f"split: expected one of {', '.join(WPP_PATHS)}, got {name!r}")
    p = np.asarray(paths)
    g = _check_groups(groups)
    if p.shape != g.shape:
        raise ValueError(f"paths: expected shape {g.shape} like groups, got {p.shape}")
    train_paths, test_paths, halve = WPP_PATHS[name]
    rng = np.random.default_rng([int(seed), int(name[3:])])
    train = np.flatnonzero(np.isin(p, train_paths))
    held = np.flatnonzero(np.isin(p, test_paths))
    if halve:
        keys = np.char.add(p[held].astype(str), np.char.add("_", g[held]))
        keep, moved = _stratified(keys, 0.5, rng)
        train, test = np.sort(np.concatenate([train, held[moved]])), held[keep]
    else:
        test = held
    if len(train) < 2 or len(test) < 1:
        raise ValueError(f"split {name}: the dataset's paths leave {len(train)} train / {len(test)} test samples")
    tr, va = _stratified(g[train], val_fraction, rng)
    return Split(name, int(seed), train[tr], train[va], np.sort(test))


def make_split(name: str, groups: np.ndarray, paths: np.ndarray | None = None, seed: int = 0) -> Split:
    """Split by name: 'random' or 'WPP1'..'WPP10' (those need ``paths``)."""
    if name == "random":
        return random_split(groups, seed)
    if name in WPP_PATHS:
        if paths is None:
            raise ValueError(f"split {name}: the dataset has no path numbers (WPP splits need a WPP dataset)")
        return wpp_split(name, paths, groups, seed)
    raise ValueError(f"split: expected one of {', '.join(SPLIT_NAMES)}, got {name!r}")
