"""``deepmp-edge export``, ``deepmp-edge verify`` and ``deepmp-edge zoo``: build, check and trust a zoo.

``export`` needs the training extra (torch), imported inside the command; it writes a new zoo
folder, or installs into an existing one only with ``--replace`` after the quality gate of
:mod:`deepmp_edge.export.zoo_install`. ``verify`` runs on the torch-free runtime and adds a torch
comparison when torch and the model's checkpoint are present. ``zoo keygen|sign|embed-cards``
manage the Ed25519 signature of the manifest (:mod:`deepmp_edge.io.signing`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import List, Optional

import typer

from deepmp_edge.cli import sweep as cli_sweep
from deepmp_edge.cli.common import EXIT_REFUSED, fail
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.splits import make_split
from deepmp_edge.io import signing
from deepmp_edge.io.zoo import TASK_DATASET as _DATASET
from deepmp_edge.io.zoo import TASK_MODELS as _MODELS
from deepmp_edge.io.zoo import (ZOO_DIR, TamperedModelError, UntrustedZooError, ZooError, load_manifest, load_model,
                                sha256_file, verify_model)

__all__ = ["register"]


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


#: Where ``export`` writes by default: a new zoo folder, never the committed zoo.
DEFAULT_EXPORT_DIR = Path("zoo-new")


def _new_metrics(prepared, opts, onnx_path: Path) -> dict:  # noqa: ANN001 (export.zoo_build.TaskData)
    """Test metrics of ``onnx_path`` on the split ``build`` used (the same held-out samples)."""
    from deepmp_edge.export.zoo_install import evaluate_onnx  # the training extra (onnx)

    test = make_split(opts.split, prepared.groups, prepared.paths, opts.data_seed).test
    src = {"image": prepared.images, "target": prepared.targets, "points": prepared.points, "start": prepared.starts}
    inputs = {k: v[test] for k, v in src.items() if v is not None}
    return evaluate_onnx(onnx_path, inputs, prepared.truth[test], prepared.groups[test])


def _install_gated(name: str, task: str, prepared, opts, target: Path, build_into, gate) -> dict:  # noqa: ANN001
    """Build into a staging zoo beside ``target``, gate against ``target``'s model, install."""
    from deepmp_edge.export.zoo_install import install, quality_gate  # the training extra (onnx)

    mid = f"{name}-{task}"
    old_card = load_manifest(target, check_signature=False)["models"].get(mid)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-staging-", dir=target.resolve().parent))
    try:
        card = build_into(staging)
        new_m = old_m = None
        try:
            new_m = _new_metrics(prepared, opts, staging / card["file"])
            if old_card is not None:
                load_model(mid, target)  # sha256 (and signature) checked before it is run
                old_m = _new_metrics(prepared, opts, target / old_card["file"])
        except (ValueError, ZooError) as exc:  # the old model cannot run on these samples
            typer.echo(f"{mid}: comparing the cards' own test metrics ({exc})", err=True)
            new_m = old_m = None
        result = quality_gate(card, old_card, new_m, old_m, gate)
        typer.echo(result.table())
        if not result.passed:
            raise fail(f"{mid}: quality gate failed, {target} left unchanged: " + "; ".join(result.failures), EXIT_REFUSED)
        return install(staging, target, mid)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def export(
    model: Optional[str] = typer.Option(None, "--model", "-m", help="Network: cnn, cnn_residual, fc, pointnet, ddmp, a comma-separated list of them (trained in that order), or all (fc and pointnet: rtp only). Required unless --list."),
    task: str = typer.Option("rtp", "--task", "-t", help="Task: rtp (RTP-RGBD, home -> nipple) or wpp (wedge paths)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset folder (default: data/rtp-rgbd or data/wpp, generated there (paper size) when absent)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="Maximum training epochs of the head (default: 150 rtp / 200 wpp)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split and the training."),
    split_seed: Optional[int] = typer.Option(None, "--split-seed", help="Seed of the split and the autoencoder only (default: --seed); a seed sweep keeps it and varies --seed (the heads' initialisation and batches)."),
    split: str = typer.Option("random", "--split", help="Train/test split: random (85/15, stratified) or WPP1 ... WPP10 (wpp only)."),
    minutes: Optional[float] = typer.Option(4.0, "--minutes", min=0, help="Wall-time cap per network, minutes (0: none)."),
    ae_epochs: int = typer.Option(60, "--ae-epochs", min=1, help="Maximum autoencoder epochs."),
    zoo_dir: Path = typer.Option(DEFAULT_EXPORT_DIR, "--zoo", help="Zoo folder to write. A new folder unless --replace."),
    replace: bool = typer.Option(False, "--replace", help="Install into the existing zoo --zoo, replacing the model there if it passes the quality gate (test AveED, the contact's end error, no worse than the replaced model's +10 % + 2 mm on the same test samples; AveMSE likewise + 1e-4 rad^2 only for a model trained with the joint loss, OOD threshold finite, <= 0.05 and <= 3 x the replaced one)."),
    ood_max: float = typer.Option(0.05, "--gate-ood-max", min=0, help="Quality gate: the largest OOD threshold accepted (mean squared reconstruction error of an image in [0, 1]; the committed models' are about 0.01)."),
    key: Optional[Path] = typer.Option(None, "--key", envvar=signing.SIGNING_KEY_ENV, help=f"Ed25519 private key (PEM) to sign the written zoo with (env {signing.SIGNING_KEY_ENV}; default: leave it unsigned, which plan and verify refuse)."),
    checkpoints: Optional[Path] = typer.Option(None, "--checkpoints", help="Checkpoint folder for the torch side of verify (default: checkpoints/)."),
    target_encoding: str = typer.Option("pixel", "--target-encoding", help="WPP target input: pixel (the paper's (u, v) / 256), fourier, nipple-polar (relative to the nipple's pixel) or polar+fourier (both); recorded in the card, the planner feeds what the card records."),
    loss: str = typer.Option("joint", "--loss", help="Head loss: joint (the paper's trajectory RMSE in joint space) or task (contact position, finger axis and a weak joint term through the Panda's forward kinematics); recorded in the card."),
    start_input: bool = typer.Option(False, "--start-input", help="WPP cnn / cnn_residual: the robot's start state (at the nipple) as an input, the motion predicted relative to it (the planner feeds it)."),
    ae_minutes: Optional[float] = typer.Option(None, "--ae-minutes", min=0, help="Wall-time cap of the autoencoder, minutes (default: --minutes; 0: none)."),
    threads: int = typer.Option(2, "--threads", min=1, help="torch intra-op threads of the training (default 2)."),
    arch: str = typer.Option("paper", "--arch", help="cnn / cnn_residual architecture: paper (the reference trunk), keypoint (plus CoordConv soft-argmax image keypoints beside it) or endpoint (WPP start-relative heads: a predicted end point and two Gauss-Newton IK steps in the graph); recorded in the card."),
    aux_keypoint: float = typer.Option(0.0, "--aux-keypoint", min=0, help="--arch keypoint: weight of the auxiliary loss pulling keypoint 0 to the demonstration's target pixel (training labels only; RTP)."),
    list_: bool = typer.Option(False, "--list", help="List the model names and exit."),
) -> None:
    """Train a model (its task's autoencoder first), export it to ONNX, verify it, write a zoo.

    Writes a NEW zoo folder (default zoo-new/); an existing zoo is only changed with --replace, after the quality gate passes (otherwise nothing is changed and the comparison is printed). Every .onnx carries its card in metadata_props. Sign the result with --key (or later with `deepmp-edge zoo sign`) and point DEEPMP_EDGE_ZOO at it to plan with it.

    Example: deepmp-edge export -m cnn_residual -t rtp --data data/rtp-rgbd --zoo zoo-lab --key lab.pem

    Exit codes: 0 ok; 2 bad input (an existing zoo without --replace); 3 the graph failed its checks or the quality gate.
    """
    if list_:
        _list_models(zoo_dir)
        return
    if task not in _MODELS:
        raise fail(f"--task: expected rtp or wpp, got {task!r}")
    if model is None:
        raise fail("--model: required (see --list)")
    names = list(_MODELS[task]) if model == "all" else [m.strip() for m in model.split(",")]
    for name in names:
        if name not in _MODELS[task]:
            raise fail(f"--model: {name!r} is not trained for task {task} (have {', '.join(_MODELS[task])}, or all)")
    existing = (zoo_dir / "manifest.json").is_file()
    if existing and not replace:
        raise fail(
            f"--zoo: {zoo_dir} is an existing zoo; export writes a new folder (pass --zoo NEW_DIR), "
            "or pass --replace to install into it after the quality gate"
        )
    if not existing and zoo_dir.is_dir() and any(zoo_dir.iterdir()):
        raise fail(f"--zoo: {zoo_dir} is a non-empty folder without a manifest (not a zoo); name a new folder")
    if key is not None:
        signing.load_private_key(key)  # a bad key fails before any training
    from deepmp_edge.export.zoo_install import GateConfig
    try:
        from deepmp_edge.export.onnx_export import ExportError
        from deepmp_edge.export.zoo_build import CHECKPOINT_DIR, BuildOptions, build, prepare
    except ImportError as exc:
        raise fail(f"export needs the training extra (pip install -e '.[train]'): {exc}")
    from deepmp_edge.sim import generate, load_dataset  # the simulator stays off the other commands' start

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
    try:
        prepared = prepare(ds, task, cfg, target_encoding=target_encoding if task == "wpp" else "pixel")
    except ValueError as exc:
        raise fail(f"--target-encoding: {exc}")
    cap = None if not minutes else 60.0 * minutes
    ae_cap = cap if ae_minutes is None else (None if not ae_minutes else 60.0 * ae_minutes)
    opts = BuildOptions(seed=seed, split=split, epochs=epochs, ae_epochs=ae_epochs, head_seconds=cap, ae_seconds=ae_cap, threads=threads,
                        split_seed=split_seed, loss=loss, start_input=start_input, arch=arch, aux_keypoint=aux_keypoint)
    try:
        opts.n_keypoints
    except ValueError as exc:
        raise fail(f"--arch: {exc}")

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

        def build_into(folder: Path, name: str = name) -> dict:
            return build(name, prepared, opts, zoo_dir=folder, checkpoint_dir=checkpoints or CHECKPOINT_DIR, on_epoch=on_epoch)

        try:
            if existing:
                card = _install_gated(name, task, prepared, opts, zoo_dir, build_into, GateConfig(ood_max=ood_max))
            else:
                card = build_into(zoo_dir)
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
    if key is not None:
        signing.sign_manifest(zoo_dir, key)
        typer.echo(f"signed {zoo_dir / signing.SIGNATURE_FILE} with key {signing.key_id(signing.load_private_key(key).public_key())}")
    else:
        typer.echo(
            f"{zoo_dir} is unsigned: plan and verify refuse it until `deepmp-edge zoo sign --key KEYFILE --zoo {zoo_dir}` "
            f"and the key is trusted (${signing.ZOO_KEY_ENV})"
        )


def _trust(zoo_keys: Optional[List[str]]) -> None:
    """Add ``--zoo-key`` values to the trusted keys of this process (``$DEEPMP_EDGE_ZOO_KEY``)."""
    if zoo_keys:
        for k in zoo_keys:
            signing.load_public_key(k)  # a bad key is bad input, before anything is read
        os.environ[signing.ZOO_KEY_ENV] = os.pathsep.join([*zoo_keys, os.environ.get(signing.ZOO_KEY_ENV, "")]).strip(os.pathsep)


_ZOO_KEY_HELP = (
    "Trust this lab public key (file: PEM or one base64 line, or the base64 key itself) besides "
    f"the project's key and ${signing.ZOO_KEY_ENV}; repeatable."
)


def verify(
    names: Optional[List[str]] = typer.Argument(None, help="Model ids, e.g. cnn_residual-rtp (default: every model in the manifest)."),
    zoo_dir: Path = typer.Option(ZOO_DIR, "--zoo", help="Zoo folder (default: $DEEPMP_EDGE_ZOO or the committed zoo)."),
    zoo_key: Optional[List[str]] = typer.Option(None, "--zoo-key", help=_ZOO_KEY_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    no_torch: bool = typer.Option(False, "--no-torch", help="Skip the torch comparison even when torch is installed."),
) -> None:
    """Check a zoo: manifest signature, sha256s, embedded cards, golden outputs, torch.

    Checks the manifest's Ed25519 signature (project key, $DEEPMP_EDGE_ZOO_KEY, --zoo-key), every model's sha256 and the card inside its .onnx, runs its golden inputs through onnxruntime (within 1e-5, relative above magnitude 1) and, where torch and checkpoints/<id>.pt exist, compares with torch.

    Example: deepmp-edge verify cnn_residual-rtp --zoo zoo-lab --zoo-key lab.pem.pub

    Exit codes: 0 all ok; 2 bad input (no manifest, unknown id, bad key); 3 unsigned, untrusted or tampered zoo, or a mismatch.
    """
    try:
        _trust(zoo_key)
    except Exception as exc:  # InputError from the key loader
        raise fail(str(exc))
    have = load_manifest(zoo_dir)["models"]  # no manifest: exit 2; untrusted: exit 3 (cli.errors)
    signer = signing.check_manifest_signature(zoo_dir)
    if not as_json:
        typer.echo(f"manifest signed by key {signer.key_id} ({'the project key' if signer.project else 'a trusted lab key'})")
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


zoo_app = typer.Typer(
    help=(
        "Trust in a model zoo: Ed25519 keys and manifest signatures, cards inside the .onnx files.\n\n"
        f"plan and verify refuse a zoo whose manifest.json is not signed (manifest.sig.json) by the project key "
        f"or a lab key named by ${signing.ZOO_KEY_ENV}.\n\n"
        "Exit codes: 0 ok; 2 bad input (missing key or manifest); 3 refused (untrusted zoo)."
    ),
    no_args_is_help=True,
)


@zoo_app.command("keygen")
def keygen_cmd(
    out: Path = typer.Argument(..., help="Private-key file to create (PEM, mode 0600); the public key goes to OUT.pub."),
) -> None:
    """Make a lab's Ed25519 key pair (never overwrites).

    Example: deepmp-edge zoo keygen ~/.config/deepmp-edge/lab.pem
    """
    try:
        key, pub = signing.generate_key(out)
    except Exception as exc:  # InputError: exists
        raise fail(str(exc))
    typer.echo(f"private key {key} (keep it off the robot PC)\npublic key  {pub}: trust it with {signing.ZOO_KEY_ENV}={pub}")


@zoo_app.command("sign")
def sign_cmd(
    key: Path = typer.Option(..., "--key", help="Ed25519 private key (PKCS#8 PEM, e.g. from `zoo keygen` or `openssl genpkey -algorithm ed25519`)."),
    zoo_dir: Path = typer.Option(ZOO_DIR, "--zoo", help="Zoo folder whose manifest.json is signed (default: $DEEPMP_EDGE_ZOO or the committed zoo)."),
) -> None:
    """Sign a zoo's manifest.json with a lab key: writes manifest.sig.json beside it.

    Every model file's sha256 is checked against the manifest first: only a consistent zoo is signed. The robot then trusts the lab's public key through DEEPMP_EDGE_ZOO_KEY.

    Example: deepmp-edge zoo sign --key lab.pem --zoo zoo-lab
    """
    try:
        priv = signing.load_private_key(key)
        cards = load_manifest(zoo_dir, check_signature=False)["models"]
    except Exception as exc:  # InputError, ZooError: nothing to sign
        raise fail(str(exc))
    for mid, card in cards.items():
        for name, sha in ((card["file"], card["sha256"]), (card["golden"]["file"], card["golden"]["sha256"])):
            path = zoo_dir / name
            actual = sha256_file(path) if path.is_file() else "missing"
            if actual != sha:
                raise fail(f"refused: {TamperedModelError(path, sha, actual)}; not signed", EXIT_REFUSED)
    out = signing.sign_manifest(zoo_dir, priv)
    typer.echo(f"signed {len(cards)} model(s): {out} (key {signing.key_id(priv.public_key())})")


@zoo_app.command("embed-cards")
def embed_cards_cmd(
    zoo_dir: Path = typer.Option(ZOO_DIR, "--zoo", help="Zoo folder (default: $DEEPMP_EDGE_ZOO or the committed zoo)."),
    key: Optional[Path] = typer.Option(None, "--key", envvar=signing.SIGNING_KEY_ENV, help=f"Private key to re-sign the updated manifest with (env {signing.SIGNING_KEY_ENV})."),
) -> None:
    """Write every model's card into its .onnx metadata_props and update the sha256s (needs onnx).

    The manifest must be trusted first; it changes, so it is re-signed with --key (or must be signed again with `zoo sign`).

    Example: deepmp-edge zoo embed-cards --zoo zoo-lab --key lab.pem
    """
    try:
        from deepmp_edge.export.zoo_install import embed_cards
    except ImportError as exc:
        raise fail(f"embed-cards needs the training extra (onnx): {exc}")
    try:
        ids = embed_cards(zoo_dir)
    except UntrustedZooError as exc:
        raise fail(f"refused: {exc}", EXIT_REFUSED)
    except ZooError as exc:
        raise fail(str(exc))
    typer.echo(f"embedded the cards of {', '.join(ids)}")
    if key is not None:
        typer.echo(f"signed {signing.sign_manifest(zoo_dir, key)}")
    else:
        typer.echo(f"{zoo_dir / 'manifest.json'} changed: sign it again with `deepmp-edge zoo sign --key KEYFILE`")


def register(app: typer.Typer) -> None:
    """Add ``export``, ``sweep``, ``verify`` and the ``zoo`` group to the ``deepmp-edge`` app."""
    app.command("export")(export)
    app.command("sweep")(cli_sweep.sweep)
    app.command("verify")(verify)
    app.add_typer(zoo_app, name="zoo")
