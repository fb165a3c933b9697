"""Export that cannot hurt: a new zoo folder by default, --replace only behind the quality gate.

The gate's rules are tested on cards (fast, exact); the CLI is tested end to end on the tiny
RTP dataset (one epoch) against a copy of the committed zoo, whose model the one-epoch model
must not replace, and against a zoo it built itself, which the same training may replace.
"""

from __future__ import annotations

import shutil

import pytest
from typer.testing import CliRunner

from deepmp_edge.cli import app
from deepmp_edge.export.zoo_install import GateConfig, quality_gate
from deepmp_edge.io import signing
from deepmp_edge.io.zoo import ZOO_DIR, load_manifest, verify_model

runner = CliRunner()
MID = "cnn_residual-rtp"


def _card(ed: float, mse: float, n: int = 80, ood: float = 0.01) -> dict:
    return {
        "model": "cnn_residual", "task": "rtp", "preprocess_version": 1,
        "metrics": {"overall": {"ave_ed_mm": ed, "ave_mse": mse, "n": n}},
        "ood": {"threshold": ood, "percentile": 99.5},
    }


def test_gate_refuses_a_worse_model_and_a_looser_ood_threshold():
    old = _card(30.0, 0.0030)
    # the export: 111.5 mm AveED and a 10x looser threshold
    bad = quality_gate(_card(111.5, 0.02, ood=0.1), old)
    assert not bad.passed
    text = " ".join(bad.failures)
    assert "AveED 111.5 mm" in text and "AveMSE" in text and "10.0 x" in text
    assert "111.5" in bad.table() and "30.0" in bad.table()
    # at the tolerance's edge: 30 mm + 10 % + 2 mm = 35 mm
    assert quality_gate(_card(34.9, 0.0032), old).passed
    assert not quality_gate(_card(35.1, 0.0032), old).passed
    assert quality_gate(_card(20.0, 0.002), old).passed  # better is fine
    for thr in (float("nan"), 0.0, -1.0, 1e9):
        assert not quality_gate(_card(20.0, 0.002, ood=thr), old).passed, thr
    assert not quality_gate(_card(20.0, 0.002, n=10), old).passed  # too few test samples
    other = _card(20.0, 0.002)
    other["preprocess_version"] = 2
    assert not quality_gate(other, old).passed


def test_gate_prefers_the_same_test_samples_over_the_cards():
    old, new = _card(10.0, 0.001), _card(40.0, 0.004)  # the cards alone say: worse
    same = lambda ed, mse: {"overall": {"ave_ed_mm": ed, "ave_mse": mse, "n": 80}}  # noqa: E731
    res = quality_gate(new, old, same(25.0, 0.003), same(26.0, 0.003))
    assert res.passed and res.basis == "same test split"
    assert quality_gate(new, old).basis == "cards" and not quality_gate(new, old).passed
    assert not quality_gate(new, old, same(40.0, 0.004), same(20.0, 0.002)).passed


def test_gate_without_a_model_to_replace_checks_the_ood_threshold_only():
    assert quality_gate(_card(500.0, 1.0), None).passed
    assert not quality_gate(_card(5.0, 0.001, ood=GateConfig().ood_max * 2), None).passed


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    """One checkpoint folder: the tiny set's autoencoder is trained once for every export here."""
    return tmp_path_factory.mktemp("ck")


def _export(data, zoo, ck, *extra):
    args = ["export", "-m", "cnn_residual", "-t", "rtp", "--data", str(data), "--epochs", "1", "--ae-epochs", "1", "--minutes", "1"]
    return runner.invoke(app, args + ["--zoo", str(zoo), "--checkpoints", str(ck), *extra])


@pytest.mark.slow
def test_export_never_touches_an_existing_zoo_without_replace_and_the_gate_refuses_a_bad_model(tiny_rtp_dir, tmp_path, ck):
    zoo = tmp_path / "zoo"
    shutil.copytree(ZOO_DIR, zoo, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    before = {p.name: p.read_bytes() for p in zoo.iterdir() if p.is_file()}
    res = _export(tiny_rtp_dir, zoo, ck)
    assert res.exit_code == 2 and "--replace" in res.output
    res = _export(tiny_rtp_dir, zoo, ck, "--replace")
    assert res.exit_code == 3, res.output
    assert "quality gate" in res.output and "FAIL" in res.output and "AveED" in res.output
    assert {p.name: p.read_bytes() for p in zoo.iterdir() if p.is_file()} == before  # nothing changed
    assert not [p for p in tmp_path.iterdir() if "staging" in p.name]
    assert verify_model(MID, zoo).ok


@pytest.mark.slow
def test_export_writes_a_new_signed_zoo_and_may_replace_with_an_equal_model(tiny_rtp_dir, tmp_path, ck, lab_zoo_key):
    zoo = tmp_path / "new"
    res = _export(tiny_rtp_dir, zoo, ck, "--key", str(lab_zoo_key))
    assert res.exit_code == 0, res.output
    assert signing.check_manifest_signature(zoo).key_id  # signed by the (trusted) lab key
    card = load_manifest(zoo)["models"][MID]
    assert verify_model(MID, zoo).ok
    # the same seed and data train the same model: within the gate, so it may be installed (the
    # tiny set's one-epoch autoencoder has an OOD threshold of about 0.15, above the default
    # ceiling 0.05, so the call raises the ceiling explicitly)
    assert card["ood"]["threshold"] > 0.05
    res = _export(tiny_rtp_dir, zoo, ck, "--replace", "--gate-ood-max", "1", "--key", str(lab_zoo_key))
    assert res.exit_code == 0, res.output
    assert "quality gate (same test split): PASSED" in res.output
    again = load_manifest(zoo)["models"][MID]
    assert again["metrics"]["overall"]["ave_ed_mm"] == pytest.approx(card["metrics"]["overall"]["ave_ed_mm"], rel=0.05)
    assert verify_model(MID, zoo).ok
