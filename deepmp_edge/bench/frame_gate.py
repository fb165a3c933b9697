"""Fit the frame-level OOD gate (:mod:`deepmp_edge.core.frame_ood`) on training frames and install it in a zoo.

Frames (RGB-D, the home camera, generator 2.1 training domain):

- fit: the training split (``random``, seed 0: the zoo cards' split) of ``data/rtp-rgbd`` and the
  first ``--extra-fit`` frames of a fresh training-domain set (seed :data:`EXTRA_SEED`, generated
  when absent);
- validation (sets the threshold, the ``--quantile`` of their scores): the validation split of
  ``data/rtp-rgbd`` and the rest of the fresh set;
- never touched here: the test split (``bench accuracy`` measures the false refusals on it, on
  fresh frames and on the non-phantom frames).

WPP frames are the same home frames (the WPP datasets store 256x256 images only), so one gate
serves both tasks.

Usage: ``python -m deepmp_edge.bench.frame_gate --zoo zoo --key KEYFILE [--data data]``
(``--key``: re-sign the manifest; without it the zoo is left unsigned).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import D435I
from deepmp_edge.core.frame_ood import FrameOODConfig, calibrate, fit_frame_ood, frame_features, frame_ood_scores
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


def fit_gate(data: Path, extra: Path, extra_fit: int, config: FrameOODConfig, log=print) -> tuple:
    """Fit and calibrate the gate; returns (model, info dict)."""
    t0 = time.perf_counter()
    main_root = data / "rtp-rgbd"
    split = random_split_of(main_root)
    x_fit = [dataset_features(main_root, config, split.train)]
    x_val = [dataset_features(main_root, config, split.val)]
    log(f"{main_root}: {len(split.train)} fit + {len(split.val)} validation frames ({time.perf_counter() - t0:.0f} s)")
    n_extra = len(dataset_ids(extra, "rtp-rgbd"))
    xe = dataset_features(extra, config)
    x_fit.append(xe[:extra_fit])
    x_val.append(xe[extra_fit:])
    log(f"{extra}: {min(extra_fit, n_extra)} fit + {max(n_extra - extra_fit, 0)} validation frames ({time.perf_counter() - t0:.0f} s)")
    xf, xv = np.concatenate(x_fit), np.concatenate(x_val)
    model = calibrate(fit_frame_ood(xf, config), xv)
    sv = frame_ood_scores(model, xv)
    info = {"fitted_on": [f"{main_root} (split random seed 0: train)", f"{extra} (seed {EXTRA_SEED}, first {extra_fit})"],
            "validated_on": [f"{main_root} (split random seed 0: val)", f"{extra} (seed {EXTRA_SEED}, after {extra_fit})"],
            "generator_version": json.loads((main_root / "dataset.json").read_text()).get("generator_version"),
            "val_refused": float(np.mean(sv > model.threshold)),
            "config": {"rows": config.rows, "cols": config.cols, "depth_scale": config.depth_scale,
                       "components": config.components, "shrinkage": config.shrinkage, "stride": config.stride},
            "fit_wall_s": round(time.perf_counter() - t0, 1)}
    return model, info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zoo", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=Path("data"))
    ap.add_argument("--extra", type=Path, default=None, help=f"fresh training-domain RTP-RGBD folder (default DATA/gate-extra, seed {EXTRA_SEED})")
    ap.add_argument("--extra-samples", type=int, default=600)
    ap.add_argument("--extra-fit", type=int, default=300)
    ap.add_argument("--quantile", type=float, default=FrameOODConfig.quantile)
    ap.add_argument("--key", type=Path, default=None, help="private key to re-sign the zoo manifest with")
    args = ap.parse_args(argv)
    extra = args.extra or args.data / "gate-extra"
    if not extra.is_dir():
        print(f"generating {args.extra_samples} fresh training-domain frames into {extra} (seed {EXTRA_SEED}) ...")
        generate("rtp-rgbd", extra, seed=EXTRA_SEED, samples=args.extra_samples)
    config = FrameOODConfig(quantile=args.quantile)
    model, info = fit_gate(args.data, extra, args.extra_fit, config)
    entry = write_frame_gate(args.zoo, model, info)
    print(json.dumps(entry, indent=1))
    if args.key is not None:
        print(f"signed: {sign_manifest(args.zoo, args.key)}")
    else:
        print("the zoo manifest is unsigned now: sign it (deepmp-edge zoo sign --key ...)")


if __name__ == "__main__":
    main()
