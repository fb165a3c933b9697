"""Fit the frame-level OOD gate (:mod:`deepmp_edge.core.frame_ood`) on training frames and install it in a zoo.

Frames (RGB-D, the home camera, generator 2.1 training domain):

- fit: the training split (``random``, seed 0: the zoo cards' split) of ``data/rtp-rgbd`` and
  every frame of the ``--fit`` folders (default: ``data/gate-extra``, seed :data:`EXTRA_SEED`,
  generated when absent);
- validation (sets the threshold: the conformal ``--quantile`` of their scores, see
  :func:`deepmp_edge.core.frame_ood.calibrate`): the validation split of ``data/rtp-rgbd`` and every
  frame of the ``--val`` folders (fresh training-domain sets, never a model's data);
- never touched here: the test split (``bench accuracy`` measures the false refusals on it, on
  fresh frames and on the non-phantom frames).

The entry records the threshold's conformal false-refusal rate (its expectation over the
validation draw, ``(n + 1 - k) / (n + 1)``, and the 95 % interval of the Beta(n + 1 - k, k) law
of the refusal rate given this draw) beside the validation frames' refused share.

WPP frames are the same home frames (the WPP datasets store 256x256 images only), so one gate
serves both tasks.

Usage: ``python -m deepmp_edge.bench.frame_gate --zoo zoo --key KEYFILE [--data data] [--fit DIR ...] [--val DIR ...]``
(``--key``: re-sign the manifest; without it the zoo is left unsigned).

The committed gate (issue 10): ``--fit data/gate-extra --val VAL`` with VAL =
``deepmp-edge dataset generate rtp-rgbd --samples 600 --seed 81020``: 947 fit and 716
validation frames, threshold 4.11 (the largest validation score). Issue 11 refitted it with the
same frames and the dome statistic (format 3, :data:`deepmp_edge.core.frame_ood.DOME_FEATURES`):
the same threshold (the dome statistic's largest validation score 3.13).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import D435I
from deepmp_edge.bench import stats
from deepmp_edge.core.frame_ood import FrameOODConfig, calibrate, conformal_rank, fit_frame_ood, frame_features, frame_ood_scores
from deepmp_edge.core.splits import make_split
from deepmp_edge.io.frame_gate import write_frame_gate
from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.io.signing import sign_manifest
from deepmp_edge.sim import generate
from deepmp_edge.sim.layout import dataset_ids

__all__ = ["EXTRA_SEED", "dataset_features", "fit_gate", "main"]

#: Seed of the extra training-domain frames the gate is fitted on (never a model's data).
EXTRA_SEED = 31415


def dataset_features(root: str | Path, config: FrameOODConfig, index: np.ndarray | None = None) -> np.ndarray:
    """Features (n, D) of the frames of an RTP-RGBD dataset folder (all, or ``index``), in id order."""
    root = Path(root)
    ids = list(dataset_ids(root, "rtp-rgbd"))
    pick = range(len(ids)) if index is None else [int(i) for i in index]
    return np.array([frame_features(read_image(root / "color_img" / f"{ids[i]}.png", D435I),
                                    read_depth(root / "depth" / f"{ids[i]}.npy", D435I), config) for i in pick])


def random_split_of(root: str | Path, seed: int = 0):
    """The zoo's ``random`` split (seed ``seed``) of an RTP-RGBD folder (groups = region letters)."""
    ids = list(dataset_ids(Path(root), "rtp-rgbd"))
    return make_split("random", np.array([i.split("_")[0] for i in ids]), None, seed)


def conformal_rate(n: int, k: int) -> dict:
    """The false-refusal rate of a threshold at the k-th smallest of n validation scores: its
    expectation (n + 1 - k) / (n + 1) and the 2.5 / 97.5 % quantiles of its Beta(n + 1 - k, k) law."""
    from scipy.stats import beta

    a, b = n + 1 - k, k
    return {"expected": a / (n + 1), "lo": float(beta.ppf(0.025, a, b)), "hi": float(beta.ppf(0.975, a, b)), "n": n, "k": k}


def fit_gate(data: Path, fit: list[Path], val: list[Path], config: FrameOODConfig, log=print) -> tuple:
    """Fit and calibrate the gate; returns (model, info dict)."""
    t0 = time.perf_counter()
    main_root = data / "rtp-rgbd"
    split = random_split_of(main_root)
    x_fit = [dataset_features(main_root, config, split.train)]
    x_val = [dataset_features(main_root, config, split.val)]
    log(f"{main_root}: {len(split.train)} fit + {len(split.val)} validation frames ({time.perf_counter() - t0:.0f} s)")
    seeds = {}
    for role, folders, xs in (("fit", fit, x_fit), ("validation", val, x_val)):
        for f in folders:
            xs.append(dataset_features(f, config))
            seeds[str(f)] = json.loads((f / "dataset.json").read_text()).get("seed")
            log(f"{f}: {len(xs[-1])} {role} frames ({time.perf_counter() - t0:.0f} s)")
    xf, xv = np.concatenate(x_fit), np.concatenate(x_val)
    model = calibrate(fit_frame_ood(xf, config), xv)
    sv = frame_ood_scores(model, xv)
    k = conformal_rank(len(sv), model.config.quantile)
    info = {"fitted_on": [f"{main_root} (split random seed 0: train)", *(f"{f} (seed {seeds[str(f)]})" for f in fit)],
            "validated_on": [f"{main_root} (split random seed 0: val)", *(f"{f} (seed {seeds[str(f)]})" for f in val)],
            "generator_version": json.loads((main_root / "dataset.json").read_text()).get("generator_version"),
            "val_refused": float(np.mean(sv > model.threshold)),
            "val_refused_ci": stats.proportion_ci(int(np.sum(sv > model.threshold)), len(sv)),
            "conformal_false_refusal": conformal_rate(len(sv), k),
            "config": {"rows": config.rows, "cols": config.cols, "depth_scale": config.depth_scale,
                       "components": config.components, "shrinkage": config.shrinkage, "stride": config.stride,
                       "descriptor": config.descriptor, "dome": config.dome, "dome_shrinkage": config.dome_shrinkage},
            "fit_wall_s": round(time.perf_counter() - t0, 1)}
    return model, info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zoo", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--fit", type=Path, nargs="*", default=None,
                    help=f"fresh training-domain RTP-RGBD folders to fit on (default DATA/gate-extra, seed {EXTRA_SEED})")
    ap.add_argument("--val", type=Path, nargs="*", default=(),
                    help="fresh training-domain RTP-RGBD folders to calibrate on (besides the validation split)")
    ap.add_argument("--extra-samples", type=int, default=600)
    ap.add_argument("--quantile", type=float, default=FrameOODConfig.quantile)
    ap.add_argument("--key", type=Path, default=None, help="private key to re-sign the zoo manifest with")
    args = ap.parse_args(argv)
    fit = list(args.fit) if args.fit else [args.data / "gate-extra"]
    if not args.fit and not fit[0].is_dir():
        print(f"generating {args.extra_samples} fresh training-domain frames into {fit[0]} (seed {EXTRA_SEED}) ...")
        generate("rtp-rgbd", fit[0], seed=EXTRA_SEED, samples=args.extra_samples)
    config = FrameOODConfig(quantile=args.quantile)
    model, info = fit_gate(args.data, fit, list(args.val), config)
    entry = write_frame_gate(args.zoo, model, info)
    print(json.dumps(entry, indent=1))
    if args.key is not None:
        print(f"signed: {sign_manifest(args.zoo, args.key)}")
    else:
        print("the zoo manifest is unsigned now: sign it (deepmp-edge zoo sign --key ...)")


if __name__ == "__main__":
    main()
