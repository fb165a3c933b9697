"""Installing an exported model into a zoo without hurting it: self-describing files, a quality gate.

* :func:`embed_card` writes a model's card into its ``.onnx`` ``metadata_props`` (so one file
  describes itself: ProMP/DMP config, preprocessing version, OOD threshold, camera, the sha of
  its training data) and updates the card's sha256 and size; :func:`embed_cards` does it for a
  whole zoo (re-sign it afterwards: the manifest changes).
* :func:`quality_gate` compares a newly built model with the one it would replace, both run by
  onnxruntime on the new model's held-out test split (the same samples), and checks that the
  new OOD threshold is sane; :func:`install` copies a staged model into the zoo.

Nothing here imports torch (``onnx`` is needed only to write metadata).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from deepmp_edge.core.metrics import group_metrics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.export.model_card import write_model_card
from deepmp_edge.io.files import write_json
from deepmp_edge.io.zoo import load_manifest, sha256_file

__all__ = [
    "CARD_PREFIX",
    "GateConfig",
    "GateResult",
    "QualityGateError",
    "card_metadata",
    "embed_card",
    "embed_cards",
    "evaluate_onnx",
    "quality_gate",
    "judged_in_joint_space",
    "install",
    "write_manifest",
]

#: Prefix of the ``metadata_props`` keys deepmp-edge writes.
CARD_PREFIX = "deepmp_edge."
#: Card keys that cannot be inside the file they describe.
_SELF_KEYS = ("sha256", "size_bytes")


class QualityGateError(Refusal):
    """A model failed the quality gate and was not installed; ``result`` holds the comparison."""

    def __init__(self, message: str, result: "GateResult") -> None:
        super().__init__(message)
        self.result = result


def card_metadata(model_id: str, card: dict) -> dict[str, str]:
    """The ``metadata_props`` of a model's ``.onnx`` (all values strings).

    ``deepmp_edge.card`` is the whole manifest card (JSON) less its own sha256 and size;
    the other keys repeat its essentials for tools that read one field.
    """
    body = {k: v for k, v in card.items() if k not in _SELF_KEYS}
    training = card.get("training") or {}
    meta = {
        "model_id": model_id,
        "card": json.dumps(body, sort_keys=True),
        "preprocess_version": str(card.get("preprocess_version")),
        "ood_threshold": repr(float((card.get("ood") or {}).get("threshold", float("nan")))),
        "training_data_sha256": str(training.get("dataset_fingerprint")),
        "training_dataset": str(training.get("dataset")),
        "camera": json.dumps({"intrinsics": card.get("intrinsics"), "extrinsics": card.get("extrinsics")}),
    }
    if "promp" in card:
        meta["promp"] = json.dumps(card["promp"], sort_keys=True)
    if "dmp" in card:
        meta["dmp"] = json.dumps(card["dmp"], sort_keys=True)
    return {CARD_PREFIX + k: v for k, v in meta.items()}


def embed_card(onnx_path: str | Path, model_id: str, card: dict) -> dict:
    """Write ``card`` into ``onnx_path``'s ``metadata_props`` and set the card's sha256 and size.

    Existing ``deepmp_edge.*`` entries are replaced; the graph is untouched. Returns ``card``
    (updated in place).
    """
    import onnx

    path = Path(onnx_path)
    model = onnx.load(str(path))
    keep = [(p.key, p.value) for p in model.metadata_props if not p.key.startswith(CARD_PREFIX)]
    del model.metadata_props[:]
    for k, v in keep + sorted(card_metadata(model_id, card).items()):
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    tmp = path.with_name(path.name + ".meta.tmp")
    onnx.save(model, str(tmp))
    os.replace(tmp, path)
    card["sha256"] = sha256_file(path)
    card["size_bytes"] = path.stat().st_size
    return card


def write_manifest(zoo_dir: str | Path, manifest: dict) -> Path:
    """Write ``manifest`` to ``zoo_dir/manifest.json`` atomically (ids sorted); the old signature
    no longer matches: sign it again."""
    path = Path(zoo_dir) / "manifest.json"
    manifest = dict(manifest, models=dict(sorted(manifest["models"].items())))
    return write_json(path, manifest)


def embed_cards(zoo_dir: str | Path) -> list[str]:
    """Embed every model's card in its ``.onnx`` and update the manifest (sha256, size).

    The manifest's signature is checked first (the cards come from a trusted manifest) and is
    stale afterwards: re-sign with ``deepmp-edge zoo sign``. Returns the model ids.
    """
    zoo_dir = Path(zoo_dir)
    manifest = load_manifest(zoo_dir)
    for mid, card in manifest["models"].items():
        embed_card(zoo_dir / card["file"], mid, card)
    write_manifest(zoo_dir, manifest)
    return sorted(manifest["models"])


def evaluate_onnx(onnx_path: str | Path, inputs: dict[str, np.ndarray], truth: np.ndarray, groups: np.ndarray, chunk: int = 64) -> dict:
    """Test metrics of a graph's ``trajectory`` output (onnxruntime, CPU) against ``truth``.

    Parameters
    ----------
    inputs : name -> (B, ...) float32 arrays (those the graph takes are used)
    truth : (B, T, 7) ground-truth trajectories (rad); groups : (B,) labels

    Returns
    -------
    :func:`deepmp_edge.core.metrics.group_metrics`'s dict (``overall`` ``ave_mse`` rad^2,
    ``ave_ed_mm`` mm)
    """
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    missing = [n for n in names if inputs.get(n) is None]
    if missing:
        raise ValueError(f"{onnx_path}: needs input(s) {', '.join(missing)}")
    n = len(truth)
    parts = [sess.run(["trajectory"], {k: np.ascontiguousarray(inputs[k][s : s + chunk], dtype=np.float32) for k in names})[0] for s in range(0, n, chunk)]
    pred = np.concatenate(parts).astype(np.float64)
    if pred.shape != truth.shape:
        raise ValueError(f"{onnx_path}: trajectory of shape {pred.shape[1:]}, the test truth has {truth.shape[1:]}")
    return group_metrics(pred, truth, groups)


@dataclass(frozen=True)
class GateConfig:
    """Tolerances of :func:`quality_gate`.

    Attributes
    ----------
    ed_rel, ed_abs_mm : float
        The new model's test AveED (the task-space metric: the contact's end error) may exceed the
        old one's by at most ``ed_rel`` x old + ``ed_abs_mm`` (mm). This is the gate's judgement.
    mse_rel, mse_abs : float
        The same for AveMSE (rad^2), applied only when the new model was trained in joint space
        (card ``training.loss_name`` ``joint`` or absent): a task-space model does not minimise
        the joint error (it leaves the redundant arm's self-motion free), so its AveMSE is reported
        beside the AveED but does not refuse it.
    ood_max_ratio : float
        The new OOD threshold may be at most this many times the old one (looser = accepts more).
    ood_max : float
        Absolute ceiling of an OOD threshold (mean squared reconstruction error of an image in [0, 1]).
    min_test_fraction : float
        The new test split must have at least this fraction of the old card's test samples.
    """

    ed_rel: float = 0.10
    ed_abs_mm: float = 2.0
    mse_rel: float = 0.10
    mse_abs: float = 1e-4
    ood_max_ratio: float = 3.0
    ood_max: float = 0.05
    min_test_fraction: float = 0.5


@dataclass
class GateResult:
    """The comparison :func:`quality_gate` made.

    Attributes
    ----------
    passed : bool
    basis : str
        ``"same test split"`` (both graphs run on the new split) or ``"cards"`` (the old model
        could not run on it; the cards' own test metrics are compared).
    new, old : dict
        ``ave_ed_mm``, ``ave_mse``, ``n`` (test samples), ``ood_threshold`` of each (old: None
        entries when there is no model to replace).
    failures : list of str
    """

    passed: bool
    basis: str
    new: dict
    old: dict
    failures: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def table(self) -> str:
        """The comparison as a few lines of text."""

        def f(v: object, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        rows = [
            f"quality gate ({self.basis}): {'PASSED' if self.passed else 'FAILED'}",
            f"  {'':<22} {'new':>12} {'replaced':>12}",
            f"  {'test AveED (mm)':<22} {f(self.new.get('ave_ed_mm'), '.1f'):>12} {f(self.old.get('ave_ed_mm'), '.1f'):>12}",
            f"  {'test AveMSE (rad^2)':<22} {f(self.new.get('ave_mse'), '.5f'):>12} {f(self.old.get('ave_mse'), '.5f'):>12}",
            f"  {'test samples (cards)':<22} {f(self.new.get('n'), 'd'):>12} {f(self.old.get('n'), 'd'):>12}",
            f"  {'OOD threshold':<22} {f(self.new.get('ood_threshold'), '.5f'):>12} {f(self.old.get('ood_threshold'), '.5f'):>12}",
        ]
        rows += [f"  FAIL {x}" for x in self.failures]
        return "\n".join(rows)


def _ood(card: dict | None) -> float | None:
    if not card:
        return None
    try:
        return float(card["ood"]["threshold"])
    except (KeyError, TypeError, ValueError):
        return float("nan")


def judged_in_joint_space(card: dict) -> bool:
    """Whether the gate also holds ``card``'s model to the joint-space AveMSE: only a model trained
    with the joint loss (the paper's; ``training.loss_name`` 'joint' or unrecorded)."""
    return ((card.get("training") or {}).get("loss_name") or "joint") == "joint"


def quality_gate(
    new_card: dict,
    old_card: dict | None,
    new_metrics: dict | None = None,
    old_metrics: dict | None = None,
    cfg: GateConfig = GateConfig(),
) -> GateResult:
    """Whether a new model may replace ``old_card``'s model.

    The judgement is the task-space metric, the contact's end error (test AveED, mm); the
    joint-space AveMSE is compared only for a model trained in joint space
    (:func:`judged_in_joint_space`); :attr:`GateResult.basis` ends in "AveED only" otherwise.

    Parameters
    ----------
    new_card, old_card : manifest cards (``old_card`` None: nothing is replaced, only the OOD
        threshold's sanity is checked)
    new_metrics, old_metrics : :func:`evaluate_onnx` results of both graphs on the same test
        samples; when either is None the cards' ``metrics`` are compared instead.
    """
    same = new_metrics is not None and old_metrics is not None
    nm = (new_metrics if same else new_card["metrics"])["overall"]
    new = {"ave_ed_mm": nm["ave_ed_mm"], "ave_mse": nm["ave_mse"], "n": int(new_card["metrics"]["overall"]["n"]), "ood_threshold": _ood(new_card)}
    old: dict = {"ave_ed_mm": None, "ave_mse": None, "n": None, "ood_threshold": None}
    failures = []
    thr = new["ood_threshold"]
    if thr is None or not math.isfinite(thr) or thr <= 0:
        failures.append(f"OOD threshold {thr} is not a positive finite number")
    elif thr > cfg.ood_max:
        failures.append(f"OOD threshold {thr:.4g} above the ceiling {cfg.ood_max:g}")
    if old_card is not None:
        om = (old_metrics if same else old_card["metrics"])["overall"]
        old = {"ave_ed_mm": om["ave_ed_mm"], "ave_mse": om["ave_mse"], "n": int(old_card["metrics"]["overall"]["n"]), "ood_threshold": _ood(old_card)}
        ed_cap = old["ave_ed_mm"] * (1 + cfg.ed_rel) + cfg.ed_abs_mm
        if not new["ave_ed_mm"] <= ed_cap:
            failures.append(
                f"test AveED {new['ave_ed_mm']:.1f} mm > {ed_cap:.1f} mm (replaced {old['ave_ed_mm']:.1f} mm "
                f"+ {100 * cfg.ed_rel:g} % + {cfg.ed_abs_mm:g} mm)"
            )
        mse_cap = old["ave_mse"] * (1 + cfg.mse_rel) + cfg.mse_abs
        if judged_in_joint_space(new_card) and not new["ave_mse"] <= mse_cap:
            failures.append(
                f"test AveMSE {new['ave_mse']:.5f} rad^2 > {mse_cap:.5f} (replaced {old['ave_mse']:.5f} "
                f"+ {100 * cfg.mse_rel:g} % + {cfg.mse_abs:g})"
            )
        if new["n"] < cfg.min_test_fraction * old["n"]:
            failures.append(f"{new['n']} test samples, fewer than {cfg.min_test_fraction:g} x the replaced model's {old['n']}")
        othr = old["ood_threshold"]
        if othr is not None and math.isfinite(othr) and othr > 0 and thr is not None and math.isfinite(thr) and thr > cfg.ood_max_ratio * othr:
            failures.append(f"OOD threshold {thr:.4g} is {thr / othr:.1f} x the replaced {othr:.4g} (at most {cfg.ood_max_ratio:g} x)")
        for key in ("model", "task", "preprocess_version"):
            if new_card.get(key) != old_card.get(key):
                failures.append(f"{key} {new_card.get(key)!r} differs from the replaced model's {old_card.get(key)!r}")
    basis = ("same test split" if same else "cards") + ("" if judged_in_joint_space(new_card) else ", AveED only")
    return GateResult(not failures, basis, new, old, failures)


def install(staging: str | Path, zoo_dir: str | Path, model_id: str) -> dict:
    """Copy ``model_id`` (its ``.onnx``, golden file and card) from the staging zoo into ``zoo_dir``.

    The files are copied under temporary names and moved into place before the manifest is
    rewritten; the zoo's signature is stale afterwards (re-sign it). Returns the card.
    """
    staging, zoo_dir = Path(staging), Path(zoo_dir)
    card = load_manifest(staging, check_signature=False)["models"][model_id]
    target = zoo_dir / "manifest.json"
    manifest = load_manifest(zoo_dir, check_signature=False) if target.is_file() else {"format": 1, "models": {}}
    (zoo_dir / "golden").mkdir(parents=True, exist_ok=True)
    for name in (card["file"], card["golden"]["file"]):
        dst = zoo_dir / name
        tmp = dst.with_name(f".{dst.name}.install.tmp")
        shutil.copyfile(staging / name, tmp)
        os.replace(tmp, dst)
    manifest["models"][model_id] = card
    write_manifest(zoo_dir, manifest)
    write_model_card(zoo_dir)
    return card
