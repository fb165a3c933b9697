"""A zoo you can trust: Ed25519-signed manifests, refusals of tampered or untrusted zoos, cards
inside the .onnx files.

Every test works on a copy of the committed zoo (signed with the project key) in tmp_path.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from deepmp_edge.cli import app
from deepmp_edge.core.errors import Refusal
from deepmp_edge.io import signing
from deepmp_edge.io.zoo import ZOO_DIR, UntrustedZooError, ZooError, load_manifest, load_model, sha256_file, verify_model

runner = CliRunner()
MID = "cnn_residual-rtp"


@pytest.fixture
def zoo(tmp_path) -> Path:
    dst = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, dst, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    return dst


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> tuple[Path, Path]:
    """A well-formed 640x480 frame (flat grey image, 0.5 m depth): plan's inputs are valid."""
    folder = tmp_path_factory.mktemp("frame")
    img, dep = folder / "f.png", folder / "f.npy"
    cv2.imwrite(str(img), np.full((480, 640, 3), 128, np.uint8))
    np.save(dep, np.full((480, 640), 0.5, np.float32))
    return img, dep


def _edit(zoo: Path, change) -> None:  # noqa: ANN001
    manifest = json.loads((zoo / "manifest.json").read_text())
    change(manifest["models"][MID], zoo)
    (zoo / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def _loose_ood(card: dict, zoo: Path) -> None:
    card["ood"]["threshold"] = 1e9


def _moved_camera(card: dict, zoo: Path) -> None:
    card["extrinsics"][0][3] += 0.10  # 10 cm


def _swapped_model(card: dict, zoo: Path) -> None:
    shutil.copyfile(zoo / "cnn-rtp.onnx", zoo / card["file"])
    card["sha256"] = sha256_file(zoo / card["file"])  # the sha updated to match the swap


def test_committed_zoo_is_signed_by_the_project_key():
    sig = signing.check_manifest_signature(ZOO_DIR)
    assert sig.project
    assert sig.key_id == signing.key_id(signing.load_public_key(signing.PROJECT_PUBLIC_KEY))
    assert load_manifest(ZOO_DIR)["models"]  # load_manifest checks the same signature


@pytest.mark.parametrize("change", [_loose_ood, _moved_camera, _swapped_model], ids=["ood-1e9", "camera-10cm", "swap-with-sha"])
def test_a_tampered_manifest_is_refused_by_the_api_verify_and_plan(zoo, frame, change):
    _edit(zoo, change)
    with pytest.raises(UntrustedZooError, match="does not match its signature"):
        load_manifest(zoo)
    with pytest.raises(Refusal):
        load_model(MID, zoo)
    res = runner.invoke(app, ["verify", MID, "--zoo", str(zoo), "--no-torch"])
    assert res.exit_code == 3, res.output
    assert "signature" in res.output
    out = zoo.parent / "plan.json"
    res = runner.invoke(app, ["plan", str(frame[0]), str(frame[1]), "--zoo", str(zoo), "--out", str(out)])
    assert res.exit_code == 3, res.output
    assert "signature" in res.output and not out.exists()


def test_an_unsigned_zoo_is_refused(zoo, frame):
    (zoo / signing.SIGNATURE_FILE).unlink()
    with pytest.raises(UntrustedZooError, match="unsigned"):
        load_manifest(zoo)
    assert runner.invoke(app, ["verify", "--zoo", str(zoo), "--no-torch"]).exit_code == 3
    res = runner.invoke(app, ["plan", str(frame[0]), str(frame[1]), "--zoo", str(zoo), "--out", str(zoo.parent / "p.json")])
    assert res.exit_code == 3 and "unsigned" in res.output


def test_a_zoo_signed_by_an_untrusted_key_is_refused_until_the_key_is_trusted(zoo, tmp_path, monkeypatch):
    key, pub = signing.generate_key(tmp_path / "other_lab")
    monkeypatch.setenv(signing.ZOO_KEY_ENV, os.environ.get(signing.ZOO_KEY_ENV, ""))  # restored afterwards
    assert runner.invoke(app, ["zoo", "sign", "--key", str(key), "--zoo", str(zoo)]).exit_code == 0
    with pytest.raises(UntrustedZooError, match="not trusted"):
        load_manifest(zoo)
    res = runner.invoke(app, ["verify", MID, "--zoo", str(zoo), "--no-torch"])
    assert res.exit_code == 3 and "not trusted" in res.output
    # trusted through the option, then through the environment variable
    ok = runner.invoke(app, ["verify", MID, "--zoo", str(zoo), "--no-torch", "--zoo-key", str(pub)])
    assert ok.exit_code == 0, ok.output
    assert "a trusted lab key" in ok.output
    monkeypatch.setenv(signing.ZOO_KEY_ENV, pub.read_text().strip())  # a base64 key itself
    assert MID in load_manifest(zoo)["models"]
    assert signing.check_manifest_signature(zoo).key_id == signing.key_id(signing.load_public_key(pub))


def test_a_forged_signature_with_the_trusted_public_key_is_refused(zoo, tmp_path):
    doc = json.loads((zoo / signing.SIGNATURE_FILE).read_text())
    _edit(zoo, _loose_ood)
    key, _ = signing.generate_key(tmp_path / "attacker")
    forged = signing.sign_bytes((zoo / "manifest.json").read_bytes(), signing.load_private_key(key))
    forged["public_key"] = doc["public_key"]  # claims to be the project's key
    (zoo / signing.SIGNATURE_FILE).write_text(json.dumps(forged))
    with pytest.raises(UntrustedZooError, match="does not match"):
        load_manifest(zoo)


def test_zoo_sign_refuses_an_inconsistent_zoo_and_keygen_never_overwrites(zoo, tmp_path):
    key, pub = signing.generate_key(tmp_path / "lab")
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600
    assert runner.invoke(app, ["zoo", "keygen", str(key)]).exit_code == 2
    shutil.copyfile(zoo / "cnn-rtp.onnx", zoo / f"{MID}.onnx")  # a file that is not the card's
    before = (zoo / signing.SIGNATURE_FILE).read_bytes()
    res = runner.invoke(app, ["zoo", "sign", "--key", str(key), "--zoo", str(zoo)])
    assert res.exit_code == 3 and "sha256" in res.output
    assert (zoo / signing.SIGNATURE_FILE).read_bytes() == before
    assert runner.invoke(app, ["zoo", "sign", "--key", str(pub), "--zoo", str(zoo)]).exit_code == 2  # a public key
    fresh = tmp_path / "new.pem"
    res = runner.invoke(app, ["zoo", "keygen", str(fresh)])
    assert res.exit_code == 0 and fresh.is_file() and Path(str(fresh) + ".pub").is_file()


def test_a_bad_trusted_key_setting_is_bad_input(zoo, monkeypatch):
    monkeypatch.setenv(signing.ZOO_KEY_ENV, "not-a-key")
    with pytest.raises(ValueError, match="public key"):
        load_manifest(zoo)
    assert runner.invoke(app, ["verify", "--zoo", str(zoo), "--zoo-key", "/nowhere/key.pub"]).exit_code == 2


def test_every_committed_onnx_carries_its_card():
    import onnxruntime as ort

    for mid, card in load_manifest(ZOO_DIR)["models"].items():
        sess = ort.InferenceSession(str(ZOO_DIR / card["file"]), providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        inside = json.loads(meta["deepmp_edge.card"])
        assert inside == json.loads(json.dumps({k: v for k, v in card.items() if k not in ("sha256", "size_bytes")}))
        assert meta["deepmp_edge.model_id"] == mid
        assert float(meta["deepmp_edge.ood_threshold"]) == card["ood"]["threshold"]
        assert meta["deepmp_edge.training_data_sha256"] == card["training"]["dataset_fingerprint"]
        assert json.loads(meta["deepmp_edge.promp"]) == card["promp"]
        assert int(meta["deepmp_edge.preprocess_version"]) == card["preprocess_version"]


def test_verify_fails_when_the_file_card_disagrees_with_the_manifest(zoo, lab_zoo_key):
    pytest.importorskip("onnx")
    from deepmp_edge.export.zoo_install import embed_card

    manifest = json.loads((zoo / "manifest.json").read_text())
    card = manifest["models"][MID]
    wrong = json.loads(json.dumps(card))
    wrong["ood"]["threshold"] *= 10
    embed_card(zoo / card["file"], MID, wrong)  # same graph, another card inside
    card["sha256"], card["size_bytes"] = wrong["sha256"], wrong["size_bytes"]
    (zoo / "manifest.json").write_text(json.dumps(manifest))
    signing.sign_manifest(zoo, lab_zoo_key)  # an insider's consistent, signed forgery
    res = verify_model(MID, zoo)
    assert not res.ok and "ood" in res.message and "card inside" in res.message
    assert verify_model("cnn-rtp", zoo).ok


def test_untrusted_zoo_is_a_zoo_error_and_a_refusal():
    assert issubclass(UntrustedZooError, ZooError) and issubclass(UntrustedZooError, Refusal)
    assert UntrustedZooError("x").exit_code == 3
