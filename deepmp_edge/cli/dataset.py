"""``deepmp-edge dataset``: generate, check and look at demonstration datasets.

The simulator (:mod:`deepmp_edge.sim`, about 80 ms to import) is imported inside each command,
so it stays off the cold start of the other commands.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import numpy as np
import typer

from deepmp_edge.cli.common import EXIT_BAD_INPUT, fail

dataset_app = typer.Typer(
    help=(
        "Demonstration datasets (RTP-RGBD, WPP, RTP-RGB) in the paper's layout: simulate, validate, view.\n\n"
        "Exit codes: 0 ok; 2 bad input (malformed dataset, existing output)."
    ),
    no_args_is_help=True,
)


class Kind(str, Enum):
    rtp_rgbd = "rtp-rgbd"
    wpp = "wpp"
    rtp_rgb = "rtp-rgb"


@dataset_app.command("generate")
def generate_cmd(
    name: Kind = typer.Argument(..., help="Which dataset to simulate: rtp-rgbd (RGB-D frames, home -> nipple), wpp (wedge paths, 256x256 images with the target disk) or rtp-rgb (RGB, phantom on a base plate)."),
    out: Path = typer.Option(..., "--out", help="Directory to create (must not exist or be empty, unless --overwrite)."),
    seed: int = typer.Option(0, "--seed", help="Random seed: same seed, same files (default: 0)."),
    samples: int | None = typer.Option(None, "--samples", min=1, help="Sample count (default: the paper's 545 rtp-rgbd / 868 wpp / 500 rtp-rgb)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset directory (default: refuse, exit 2)."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Worker processes (default: up to 2, the CPU count)."),
    domain: str = typer.Option("train", "--domain", help="Scene domain: 'train', or 'shift' (held out: parameters outside the training ranges)."),
) -> None:
    """Simulate a dataset in the paper's layout (atomically: nothing is left on failure).

    Example: deepmp-edge dataset generate rtp-rgbd --out data/rtp-rgbd --samples 100 --seed 1

    Exit codes: 0 written; 2 bad input (existing output without --overwrite, bad option).
    """
    from deepmp_edge.sim import generate, sample_specs

    if domain not in ("train", "shift"):
        raise fail(f"--domain: expected 'train' or 'shift', got {domain!r}", EXIT_BAD_INPUT)
    total = len(sample_specs(name.value, samples))
    with typer.progressbar(length=total, label=f"{name.value}") as bar:
        try:
            path = generate(name.value, out, seed=seed, samples=samples, progress=lambda done, _t: bar.update(1),
                            overwrite=overwrite, workers=workers, domain=domain)
        except FileExistsError as exc:
            raise fail(str(exc), EXIT_BAD_INPUT) from None
    typer.echo(f"wrote {total} samples to {path}")


def _summary(path: Path) -> dict:
    from deepmp_edge.sim import load_dataset
    from deepmp_edge.sim.layout import detect_kind
    from deepmp_edge.sim.sheet import default_config

    kind = detect_kind(path)
    ds = load_dataset(path, default_config(kind))
    lengths = [len(t) for t in ds.trajectories]
    groups, counts = np.unique(ds.groups, return_counts=True)
    out = {
        "path": str(path),
        "kind": ds.kind,
        "n_samples": len(ds),
        "counts": {str(g): int(c) for g, c in zip(groups, counts)},
        "image_shape": list(ds.images.shape[1:]),
        "trajectory_length": {"min": min(lengths), "max": max(lengths), "mean": round(float(np.mean(lengths)), 1)},
        "weights_range": [round(float(ds.weights.min()), 4), round(float(ds.weights.max()), 4)],
        "with_meta": sum(m is not None for m in ds.meta),
        "generator_version": ds.info.get("generator_version"),
        "seed": ds.info.get("seed"),
    }
    if ds.depth is not None:
        out["depth_valid_fraction"] = round(float((ds.depth > 0).mean()), 4)
    if ds.paths is not None:
        p, c = np.unique(ds.paths, return_counts=True)
        out["paths"] = {int(a): int(b) for a, b in zip(p, c)}
    return out


@dataset_app.command("check")
def check_cmd(
    path: Path = typer.Argument(..., help="Dataset directory (generated or recorded, in the paper's layout)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Validate every file of a dataset directory (generated or real) and summarise it.

    Example: deepmp-edge dataset check data/wpp --json

    Exit codes: 0 valid; 2 a malformed dataset (the first problem, naming the file).
    """
    from deepmp_edge.sim import DatasetError

    try:
        summary = _summary(path)
    except DatasetError as exc:
        raise fail(str(exc), EXIT_BAD_INPUT) from None
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(f"ok: {summary['kind']} dataset, {summary['n_samples']} samples at {path}")
    for key, value in summary.items():
        if key not in ("path", "kind", "n_samples"):
            typer.echo(f"  {key:<20} {value}")


@dataset_app.command("show")
def show_cmd(
    path: Path = typer.Argument(..., help="Dataset directory (generated or recorded, in the paper's layout)."),
    out: Path = typer.Option(..., "--out", help="PNG file to write (1280 px wide)."),
    images: int = typer.Option(12, "--images", min=1, max=48, help="Number of sample images, spread over the groups (default: 12)."),
) -> None:
    """Draw a contact sheet: images with the landmark marked, end points over the table, counts.

    The legend above the images names the markers: red cross = the demonstration's end (forward kinematics of its last sample projected into the image; for WPP the recorded target pixel), green ring = the ground-truth target pixel from meta/.

    Example: deepmp-edge dataset show data/rtp-rgbd --out sheet.png --images 8

    Exit codes: 0 written; 2 a malformed dataset.
    """
    from deepmp_edge.sim import DatasetError
    from deepmp_edge.sim.sheet import contact_sheet

    try:
        written = contact_sheet(path, out, n_images=images)
    except DatasetError as exc:
        raise fail(str(exc), EXIT_BAD_INPUT) from None
    typer.echo(f"wrote {written}")


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")
