"""The zoo runtime: manifest, sha256 integrity, golden verification, the CLI, no torch at run time.

A tiny zoo is built once per module from a synthetic dataset (two epochs, so it is fast) and
copied into each test's tmp_path before anything is tampered with.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge.cli import app
from deepmp_edge.core.robot import HOME
from deepmp_edge.io.zoo import (
    ZOO_DIR,
    TamperedModelError,
    ZooError,
    load_golden,
    load_manifest,
    load_model,
    sha256_file,
    verify_model,
)


def _fake_dataset(task: str, n: int = 20, seed: int = 0) -> SimpleNamespace:
    """A dataset with the loader's fields: flat-coloured images, smooth reaches, constant depth."""
    rng = np.random.default_rng(seed)
    labels = ["A", "B", "C", "D"] if task == "rtp" else ["I", "II", "III", "IV"]
    h, w = (480, 640) if task == "rtp" else (256, 256)
    trajs, imgs = [], []
    for _ in range(n):
        goal = HOME + rng.normal(0, 0.2, 7)
        s = np.linspace(0, 1, int(rng.integers(80, 200)))[:, None]
        trajs.append(HOME + (goal - HOME) * (3 * s**2 - 2 * s**3))
        imgs.append(np.broadcast_to(rng.integers(0, 255, 3).astype(np.uint8), (h, w, 3)))
    return SimpleNamespace(
        kind=task,
        ids=np.array([f"{i:03d}" for i in range(n)]),
        images=np.stack(imgs),
        depth=np.full((n, 480, 640), 0.5, np.float32) if task == "rtp" else None,
        trajectories=trajs,
        targets=None if task == "rtp" else rng.uniform(50, 200, (n, 2)).astype(np.float32),
        groups=np.array([labels[i % 4] for i in range(n)]),
        paths=None if task == "rtp" else np.arange(n) % 7 + 1,
        info={"generator_version": "test", "seed": seed},
    )


@pytest.fixture(scope="module")
def built_zoo(tmp_path_factory) -> Path:
    from deepmp_edge.export.zoo_build import BuildOptions, build, prepare

    root = tmp_path_factory.mktemp("zoo")
    opts = BuildOptions(epochs=2, ae_epochs=1)
    for model, task in (("cnn_residual", "rtp"), ("ddmp", "wpp")):
        build(model, prepare(_fake_dataset(task), task), opts, zoo_dir=root / "zoo", checkpoint_dir=root / "ck")
    return root


def _forge(zoo: Path, manifest: dict, lab_key: Path) -> None:
    """Write a changed manifest and re-sign it with the trusted lab key (an insider's forgery)."""
    from deepmp_edge.io.signing import sign_manifest

    (zoo / "manifest.json").write_text(json.dumps(manifest))
    sign_manifest(zoo, lab_key)


@pytest.fixture
def zoo(built_zoo, tmp_path) -> Path:
    dst = tmp_path / "zoo"
    shutil.copytree(built_zoo / "zoo", dst)
    return dst


def test_manifest_cards_follow_the_contract(zoo):
    cards = load_manifest(zoo)["models"]
    assert set(cards) == {"cnn_residual-rtp", "ddmp-wpp"}
    rtp, wpp = cards["cnn_residual-rtp"], cards["ddmp-wpp"]
    assert [i["name"] for i in rtp["inputs"]] == ["image"]
    assert [i["name"] for i in wpp["inputs"]] == ["image", "target", "start"]
    assert [o["name"] for o in rtp["outputs"]] == ["weights", "trajectory", "ood_score"]
    assert wpp["outputs"][0] == {"name": "dmp_params", "shape": ["batch", 182], "dtype": "float32"}
    assert rtp["outputs"][1]["shape"] == ["batch", 150, 7]
    assert np.array(rtp["residual_cov"]).shape == (56, 56) and np.array(wpp["residual_cov"]).shape == (70, 70)
    assert rtp["sha256"] == sha256_file(zoo / rtp["file"])
    assert set(rtp["metrics"]["test"]) <= {"A", "B", "C", "D"} and rtp["metrics"]["overall"]["n"] == rtp["training"]["sizes"]["test"]
    assert rtp["parity_max_abs"] <= 1e-5 and wpp["parity_per_output"]["trajectory"] <= 1e-5
    assert rtp["ood"]["percentile"] == 99.5 and rtp["ood"]["threshold"] > 0
    for key in ("promp", "preprocess_version", "intrinsics", "extrinsics", "departures", "opset", "golden"):
        assert key in rtp
    assert "dmp" in wpp
    cond = rtp["metrics_start_conditioned"]  # ProMP models: also conditioned on the known start state
    assert cond["overall"]["n"] == rtp["metrics"]["overall"]["n"] and "metrics_start_conditioned" not in wpp


def test_verify_passes_on_an_untouched_zoo(zoo):
    for mid in ("cnn_residual-rtp", "ddmp-wpp"):
        res = verify_model(mid, zoo)
        assert res.ok and res.sha256_ok, res.message
        assert res.golden_max_abs is not None and res.golden_max_abs < 1e-3


def test_run_matches_the_golden_outputs_and_the_rollout_starts_at_start(zoo):
    model = load_model("ddmp-wpp", zoo, threads=1)
    inputs, expected = load_golden(model.card, zoo)
    out = model.run(**inputs)
    np.testing.assert_allclose(out["trajectory"], expected["trajectory"], atol=1e-5)
    np.testing.assert_allclose(out["trajectory"][:, 0], inputs["start"], atol=1e-5)
    single = model.run(image=inputs["image"][0], target=inputs["target"][0], start=inputs["start"][0])
    assert single["trajectory"].shape == (1, 150, 7)


def test_flipped_byte_in_a_model_file_is_caught(zoo):
    path = zoo / "cnn_residual-rtp.onnx"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(TamperedModelError, match="sha256"):
        load_model("cnn_residual-rtp", zoo)
    res = verify_model("cnn_residual-rtp", zoo)
    assert not res.ok and not res.sha256_ok
    assert verify_model("ddmp-wpp", zoo).ok  # the other model is untouched


def test_manifest_sha256_mismatch_is_caught(zoo, lab_zoo_key):
    from deepmp_edge.io.zoo import UntrustedZooError

    manifest = json.loads((zoo / "manifest.json").read_text())
    sha = manifest["models"]["ddmp-wpp"]["sha256"]
    manifest["models"]["ddmp-wpp"]["sha256"] = ("0" if sha[0] != "0" else "1") + sha[1:]
    (zoo / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UntrustedZooError, match="does not match its signature"):
        load_model("ddmp-wpp", zoo)
    _forge(zoo, manifest, lab_zoo_key)  # signed, but the file still differs from its card
    with pytest.raises(TamperedModelError):
        load_model("ddmp-wpp", zoo)
    assert not verify_model("ddmp-wpp", zoo).sha256_ok


def test_changed_golden_outputs_fail_verification(zoo, lab_zoo_key):
    card = load_manifest(zoo)["models"]["cnn_residual-rtp"]
    gpath = zoo / card["golden"]["file"]
    with np.load(gpath) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["out_trajectory"] = arrays["out_trajectory"] + 1e-3
    np.savez_compressed(gpath, **arrays)
    manifest = json.loads((zoo / "manifest.json").read_text())
    manifest["models"]["cnn_residual-rtp"]["golden"]["sha256"] = sha256_file(gpath)  # a consistent forgery
    _forge(zoo, manifest, lab_zoo_key)
    res = verify_model("cnn_residual-rtp", zoo)
    assert not res.ok and res.sha256_ok and "trajectory" in res.message


def test_run_validates_its_inputs(zoo):
    model = load_model("ddmp-wpp", zoo)
    img = np.zeros((2, 3, 256, 256), np.float32)
    with pytest.raises(ZooError, match="missing input"):
        model.run(image=img, target=np.zeros((2, 2)))
    with pytest.raises(ZooError, match="target: expected shape"):
        model.run(image=img, target=np.zeros((2, 3)), start=np.zeros((2, 7)))
    with pytest.raises(ZooError, match="batch size"):
        model.run(image=img, target=np.zeros((1, 2)), start=np.zeros((2, 7)))
    with pytest.raises(ZooError, match="does not take"):
        model.run(image=img, target=np.zeros((2, 2)), start=np.zeros((2, 7)), points=np.zeros((2, 1024, 3)))
    with pytest.raises(ZooError, match="not in the zoo"):
        load_model("nope-rtp", zoo)


def test_other_preprocessing_version_is_refused(zoo, lab_zoo_key):
    manifest = json.loads((zoo / "manifest.json").read_text())
    manifest["models"]["ddmp-wpp"]["preprocess_version"] = -1
    _forge(zoo, manifest, lab_zoo_key)
    with pytest.raises(ZooError, match="preprocessing version"):
        load_model("ddmp-wpp", zoo)


def test_cli_verify_prints_a_table_and_exits_3_on_tampering(zoo):
    runner = CliRunner()
    ok = runner.invoke(app, ["verify", "--zoo", str(zoo), "--no-torch"])
    assert ok.exit_code == 0, ok.output
    assert "cnn_residual-rtp" in ok.output and "ddmp-wpp" in ok.output
    path = zoo / "ddmp-wpp.onnx"
    raw = bytearray(path.read_bytes())
    raw[-10] ^= 0xFF
    path.write_bytes(bytes(raw))
    bad = runner.invoke(app, ["verify", "--zoo", str(zoo), "--json", "--no-torch"])
    assert bad.exit_code == 3
    rows = {r["model_id"]: r for r in json.loads(bad.output)}
    assert rows["cnn_residual-rtp"]["ok"] and not rows["ddmp-wpp"]["ok"]
    assert runner.invoke(app, ["verify", "nope-rtp", "--zoo", str(zoo)]).exit_code == 2


def test_torch_side_of_verify_matches_the_checkpoint(zoo, built_zoo):
    from deepmp_edge.export.zoo_build import torch_parity

    found = torch_parity("ddmp-wpp", zoo, built_zoo / "ck")
    assert found is not None and found[1] and found[0] < 1e-3
    assert torch_parity("ddmp-wpp", zoo, built_zoo / "nowhere") is None


def test_runtime_never_imports_torch(zoo):
    code = (
        "import sys, numpy as np\n"
        "from deepmp_edge.io.zoo import load_model, load_golden, verify_model\n"
        f"m = load_model('cnn_residual-rtp', {str(zoo)!r})\n"
        f"inp, _ = load_golden(m.card, {str(zoo)!r})\n"
        "m.run(**inp)\n"
        f"assert verify_model('ddmp-wpp', {str(zoo)!r}).ok\n"
        "import deepmp_edge.cli.zoo, deepmp_edge.core.metrics, deepmp_edge.core.splits\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(not (ZOO_DIR / "manifest.json").is_file(), reason="the committed zoo is not built yet")
def test_committed_zoo_verifies():
    manifest = load_manifest(ZOO_DIR)
    for mid, card in manifest["models"].items():
        res = verify_model(mid)
        assert res.ok, f"{mid}: {res.message}"
        assert card["parity_per_output"]["trajectory"] <= 1e-5


def test_model_card_is_rendered_from_the_manifest(zoo):
    from deepmp_edge.export.model_card import BEGIN, END, write_model_card

    text = (zoo / "README.md").read_text()
    assert BEGIN in text and END in text
    m = load_manifest(zoo)["models"]["cnn_residual-rtp"]["metrics"]["overall"]
    assert f"**{m['ave_mse']:.4f}**" in text  # the numbers come from the manifest
    assert "cnn-rtp | not built" in text
    (zoo / "README.md").write_text("# hand-written intro\n\n" + text + "\nhand-written outro\n")
    write_model_card(zoo)
    again = (zoo / "README.md").read_text()
    assert again.startswith("# hand-written intro") and "hand-written outro" in again and again.count(BEGIN) == 1


def test_cli_export_trains_exports_and_verifies_on_a_generated_dataset(tiny_wpp_dir, tmp_path):
    runner = CliRunner()
    zoo, ck = tmp_path / "zoo", tmp_path / "ck"
    args = ["export", "--model", "cnn_residual", "--task", "wpp", "--data", str(tiny_wpp_dir), "--epochs", "2", "--ae-epochs", "1"]
    res = runner.invoke(app, args + ["--zoo", str(zoo), "--checkpoints", str(ck)])
    assert res.exit_code == 0, res.output
    assert "cnn_residual-wpp: test AveMSE" in res.output
    card = load_manifest(zoo)["models"]["cnn_residual-wpp"]
    assert card["training"]["dataset"] == "wpp" and card["training"]["epochs_run"] <= 2
    assert (ck / "cnn_residual-wpp.pt").is_file() and (ck / "ae-wpp.pt").is_file()
    assert verify_model("cnn_residual-wpp", zoo).ok
    assert runner.invoke(app, ["export", "--model", "fc", "--task", "wpp", "--data", str(tiny_wpp_dir), "--zoo", str(zoo)]).exit_code == 2


def test_a_seed_sweep_keeps_the_split_and_the_autoencoder(built_zoo, tmp_path):
    """--split-seed: another training seed of the head on the same split and frozen autoencoder."""
    from deepmp_edge.export.zoo_build import BuildOptions, build, prepare

    data = prepare(_fake_dataset("rtp"), "rtp")
    base = load_manifest(built_zoo / "zoo")["models"]["cnn_residual-rtp"]
    ck = tmp_path / "ck"
    shutil.copytree(built_zoo / "ck", ck)
    card = build("cnn_residual", data, BuildOptions(epochs=2, ae_epochs=1, seed=3, split_seed=0), zoo_dir=tmp_path / "zoo", checkpoint_dir=ck)
    t, t0 = card["training"], base["training"]
    assert (t["seed"], t["split_seed"], t0["split_seed"]) == (3, 0, 0)
    assert t["sizes"] == t0["sizes"] and card["golden"]["n"] == base["golden"]["n"]
    assert t["autoencoder"] == t0["autoencoder"]  # reused from the checkpoint, not retrained
    assert len(t["curve"]["val"]) == t["epochs_run"] and len(t["autoencoder"]["curve"]["train"]) == t["autoencoder"]["epochs_run"]
    import torch

    other = build("cnn_residual", data, BuildOptions(epochs=2, ae_epochs=1, seed=3), zoo_dir=tmp_path / "zoo3", checkpoint_dir=ck)
    assert other["training"]["split_seed"] == 3  # without --split-seed the seed draws the split and the autoencoder
    assert json.loads(torch.load(ck / "ae-rtp.pt", weights_only=True)["key"])["train"]["seed"] == 3  # retrained


def test_the_model_card_renders_the_seed_sweep(zoo):
    from deepmp_edge.export.model_card import render_model_card

    manifest = load_manifest(zoo)
    card = manifest["models"]["cnn_residual-rtp"]
    assert "### Training seeds" not in render_model_card(manifest)
    card["training"]["seed_sweep"] = [
        {"seed": s, "best_val_rmse": v, "test_ave_ed_mm": e, "epochs_run": 40 + s, "stopped": "early stopping"}
        for s, v, e in ((0, 0.02, 10.0), (1, 0.03, 12.0), (2, 0.025, 14.0))
    ]
    text = render_model_card(manifest)
    assert "### Training seeds" in text
    assert "| cnn_residual-rtp | 3 | 0 | 0.0200, 0.0300, 0.0250 | 10.0, 12.0, 14.0 | 12.0 ± 2.0 |" in text
