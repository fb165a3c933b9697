"""``deepmp-edge export`` and ``deepmp-edge verify``: build and check the model zoo.

``export`` needs the training extra (torch), imported inside the command; ``verify`` runs on the
torch-free runtime and adds a torch comparison when torch and the model's checkpoint are present.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from deepmp_edge.io.zoo import TASK_DATASET as _DATASET
from deepmp_edge.io.zoo import TASK_MODELS as _MODELS
from deepmp_edge.io.zoo import ZOO_DIR, ZooError, load_manifest, verify_model

__all__ = ["register"]

EXIT_REFUSED = 3  # deepmp_edge.cli.EXIT_REFUSED (not imported here: cli imports this module)


def fail(message: str, code: int = 2) -> typer.Exit:
    """deepmp_edge.cli.fail, imported at call time (this module is imported by cli itself)."""
    from deepmp_edge.cli import fail as _fail

    return _fail(message, code)


def _list_models(zoo_dir: Path) -> None:
    try:
        have = load_manifest(zoo_dir)["models"]
    except ZooError:
        have = {}
    typer.echo(f"{'model':<14} {'task':<5} {'id':<18} in zoo")
    for task, names in _MODELS.items():
        for name in names:
            mid = f"{name}-{task}"
            typer.echo(f"{name:<14} {task:<5} {mid:<18} {'yes' if mid in have else 'no'}")


def export(
    model: Optional[str] = typer.Option(None, "--model", "-m", help="cnn, cnn_residual, fc, pointnet, ddmp, or all"),
    task: str = typer.Option("rtp", "--task", "-t", help="rtp (RTP-RGBD) or wpp"),
    data: Optional[Path] = typer.Option(None, "--data", help="dataset folder (generated into data/ when omitted)"),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="maximum epochs (default 150 rtp / 200 wpp)"),
    seed: int = typer.Option(0, "--seed", help="seed of the split and the training"),
    split: str = typer.Option("random", "--split", help="random (85/15) or WPP1 ... WPP10"),
    minutes: Optional[float] = typer.Option(4.0, "--minutes", help="wall-time cap per network (0: none)"),
    ae_epochs: int = typer.Option(60, "--ae-epochs", min=1, help="maximum autoencoder epochs"),
    zoo_dir: Path = typer.Option(ZOO_DIR, "--zoo", help="zoo folder to update"),
    checkpoints: Optional[Path] = typer.Option(None, "--checkpoints", help="checkpoint folder (default checkpoints/)"),
    list_: bool = typer.Option(False, "--list", help="list the model names and exit"),
) -> None:
    """Train a model (its task's autoencoder first), export it to ONNX, verify it, update the zoo.

    Exit codes: 0 ok; 2 bad input; 3 the exported graph failed its checks.
    """
    if list_:
        _list_models(zoo_dir)
        return
    if task not in _MODELS:
        raise fail(f"--task: expected rtp or wpp, got {task!r}")
    if model is None:
        raise fail("--model: required (see --list)")
    names = list(_MODELS[task]) if model == "all" else [model]
    for name in names:
        if name not in _MODELS[task]:
            raise fail(f"--model: {name!r} is not trained for task {task} (have {', '.join(_MODELS[task])}, or all)")
    try:
        from deepmp_edge.export.onnx_export import ExportError
        from deepmp_edge.export.zoo_build import CHECKPOINT_DIR, BuildOptions, build, prepare
    except ImportError as exc:
        raise fail(f"export needs the training extra (pip install -e '.[train]'): {exc}")
    from deepmp_edge.sim import generate, load_dataset
    from deepmp_edge.core.promp import ProMPConfig

    if data is None:
        data = Path("data") / _DATASET[task]
        if not data.is_dir():
            typer.echo(f"generating the {_DATASET[task]} dataset into {data} ...")
            generate(_DATASET[task], data, seed=seed)
    elif not data.is_dir():
        raise fail(f"--data: {data} is not a folder")
    cfg = ProMPConfig.for_task(task)
    try:
        ds = load_dataset(data, cfg)
    except ValueError as exc:
        raise fail(f"--data: {exc}")
    prepared = prepare(ds, task, cfg)
    cap = None if not minutes else 60.0 * minutes
    opts = BuildOptions(seed=seed, split=split, epochs=epochs, ae_epochs=ae_epochs, head_seconds=cap, ae_seconds=cap)

    state: dict = {}

    def on_epoch(label: str, rep) -> None:  # noqa: ANN001 (export.train.EpochReport)
        if state.get("label") != label:
            if "bar" in state:
                state["bar"].__exit__(None, None, None)
            state["label"] = label
            state["bar"] = typer.progressbar(length=rep.epochs, label=f"{label:<18}", show_pos=True).__enter__()
        bar = state["bar"]
        bar.label = f"{label:<18} val {rep.val_loss:.4g} (best {rep.best_val:.4g})"
        bar.update(1)

    for name in names:
        try:
            card = build(name, prepared, opts, zoo_dir=zoo_dir, checkpoint_dir=checkpoints or CHECKPOINT_DIR, on_epoch=on_epoch)
        except ExportError as exc:
            raise fail(str(exc), EXIT_REFUSED)
        except ValueError as exc:
            raise fail(str(exc))
        finally:
            if "bar" in state:
                state.pop("bar").__exit__(None, None, None)
                state.pop("label", None)
        m = card["metrics"]["overall"]
        t = card["training"]
        typer.echo(
            f"{name}-{task}: test AveMSE {m['ave_mse']:.5f} rad^2, AveED {m['ave_ed_mm']:.1f} mm; "
            f"{t['epochs_run']} epochs (best {t['best_epoch']}, {t['stopped']}), {t['wall_s']:.0f} s; "
            f"parity {card['parity_max_abs']:.1e}; wrote {zoo_dir / card['file']}"
        )


def verify(
    names: Optional[List[str]] = typer.Argument(None, help="model ids (default: every model in the manifest)"),
    zoo_dir: Path = typer.Option(ZOO_DIR, "--zoo", help="zoo folder"),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table"),
    no_torch: bool = typer.Option(False, "--no-torch", help="skip the torch comparison even when torch is installed"),
) -> None:
    """Check every model's sha256, run its golden inputs through onnxruntime, compare with torch.

    Exit codes: 0 all ok; 2 bad input (no manifest, unknown id); 3 a mismatch or a tampered file.
    """
    try:
        have = load_manifest(zoo_dir)["models"]
    except ZooError as exc:
        raise fail(str(exc))
    ids = list(names) if names else sorted(have)
    unknown = [i for i in ids if i not in have]
    if unknown:
        raise fail(f"unknown model id(s) {', '.join(unknown)} (have {', '.join(sorted(have))})")
    torch_parity = None
    if not no_torch:
        try:
            from deepmp_edge.export.zoo_build import torch_parity
        except ImportError:
            torch_parity = None
    results = []
    for mid in ids:
        res = verify_model(mid, zoo_dir)
        if res.ok and torch_parity is not None:
            try:
                found = torch_parity(mid, zoo_dir)
            except Exception as exc:  # a checkpoint that does not fit the graph is a mismatch
                found, res.ok, res.message = None, False, f"torch checkpoint: {exc}"
            if found is not None:
                res.torch_max_abs, within = found
                if not within:
                    res.ok, res.message = False, f"torch differs by {res.torch_max_abs:.2e}"
        results.append(res)
    if as_json:
        typer.echo(json.dumps([r.to_dict() for r in results], indent=1))
    else:
        typer.echo(f"{'model':<18} {'sha256':<7} {'golden':>9} {'torch':>9}  status")
        for r in results:
            gold = "-" if r.golden_max_abs is None else f"{r.golden_max_abs:.1e}"
            tor = "-" if r.torch_max_abs is None else f"{r.torch_max_abs:.1e}"
            typer.echo(f"{r.model_id:<18} {'ok' if r.sha256_ok else 'BAD':<7} {gold:>9} {tor:>9}  {r.message if not r.ok else 'ok'}")
    if not all(r.ok for r in results):
        raise typer.Exit(EXIT_REFUSED)


def register(app: typer.Typer) -> None:
    """Add ``export`` and ``verify`` to the ``deepmp-edge`` app."""
    app.command("export")(export)
    app.command("verify")(verify)
