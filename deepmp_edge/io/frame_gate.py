"""The frame-level OOD gate's statistics file in the zoo: written, loaded and sha256-checked like a model.

The zoo manifest carries one top-level entry beside ``models``::

    "frame_ood": {"file": "frame_ood.npz", "sha256": "<hex>", "size_bytes": n, "threshold": t, ...}

The manifest is signed (:mod:`deepmp_edge.io.signing`), so the entry's sha256 vouches for the
``.npz``; :func:`load_frame_gate` checks the signature, then the file's sha256 before numpy reads
it (a mismatch raises :class:`~deepmp_edge.io.zoo.TamperedModelError`, exit 3), then its layout
(:meth:`deepmp_edge.core.frame_ood.FrameOODModel.from_arrays`). The maths is
:mod:`deepmp_edge.core.frame_ood`.

:meth:`FrameGate.check` is the planner's one call (in ``Planner.perceive``, once per frame;
:func:`check_frame` loads and checks in one go): it refuses a frame whose score is above the
threshold with :class:`FrameOutOfDistribution` (a :class:`~deepmp_edge.core.errors.Refusal`, exit 3),
its one-line message naming the score, the threshold and the statistic that decided.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.frame_ood import FrameOODModel, frame_features, frame_ood_parts
from deepmp_edge.io.files import write_json
from deepmp_edge.io.zoo import ZOO_DIR, TamperedModelError, ZooError, load_manifest, sha256_file

__all__ = ["FRAME_OOD_KEY", "FRAME_OOD_FILE", "FrameOutOfDistribution", "FrameGate", "load_frame_gate", "check_frame",
           "write_frame_gate"]

#: The manifest's top-level key of the gate's entry, and the statistics file's default name.
FRAME_OOD_KEY = "frame_ood"
FRAME_OOD_FILE = "frame_ood.npz"

_WHY = {
    "grid mahalanobis": "the frame's layout is far outside the training frames' variation",
    "grid residual": "the frame varies in a way no training frame does",
    "descriptor": "the object on the table is unlike any training phantom (shape, height or look)",
    "dome": "the dome's shape, colour and depth holes together are unlike any training phantom's (e.g. taller and darker)",
}


class FrameOutOfDistribution(Refusal):
    """The RGB-D frame is unlike every training frame: no plan is made from it (exit 3).

    Attributes
    ----------
    score, threshold : float
    part : str, the statistic (:data:`deepmp_edge.core.frame_ood.PARTS`) with the largest ratio
    """

    def __init__(self, score: float, threshold: float, part: str, who: str = "") -> None:
        where = f" for {who}" if who else ""
        super().__init__(f"out of distribution{where}: frame OOD score {score:.3g} > threshold {threshold:.3g} "
                         f"({part}: {_WHY.get(part, part)})")
        self.score, self.threshold, self.part = float(score), float(threshold), part


@dataclass(frozen=True)
class FrameGate:
    """A loaded, checked frame gate.

    Attributes
    ----------
    model : FrameOODModel (its threshold set)
    entry : dict, the manifest entry
    """

    model: FrameOODModel
    entry: dict

    @property
    def threshold(self) -> float:
        return float(self.model.threshold)

    def parts(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The frame's statistics over their training medians, shape (P,) (the model's
        :attr:`~deepmp_edge.core.frame_ood.FrameOODModel.part_names`: 4 with the dome statistic, else 3)."""
        x = frame_features(rgb, depth, self.model.config)[None]
        return frame_ood_parts(self.model, x)[0] / self.model.refs

    def score(self, rgb: np.ndarray, depth: np.ndarray) -> float:
        """The frame's OOD score (about 1 for a typical training frame; refused above :attr:`threshold`)."""
        return float(np.max(self.parts(rgb, depth)))

    def check(self, rgb: np.ndarray, depth: np.ndarray, who: str = "") -> float:
        """The frame's score, or :class:`FrameOutOfDistribution` when it is above the threshold
        (or not finite)."""
        p = self.parts(rgb, depth)
        s = float(np.max(p))
        if not np.isfinite(s) or s > self.threshold:
            names = self.model.part_names
            part = names[int(np.nanargmax(p))] if np.isfinite(p).any() else names[0]
            raise FrameOutOfDistribution(s, self.threshold, part, who)
        return s


def load_frame_gate(zoo_dir: str | Path = ZOO_DIR, manifest: dict | None = None) -> FrameGate:
    """Read and check the zoo's frame gate.

    Parameters
    ----------
    manifest : the zoo's manifest as already loaded (and signature-checked) by the caller; None:
        load and check it here

    Raises
    ------
    UntrustedZooError : the manifest is not signed by a trusted key
    TamperedModelError : the statistics file's sha256 differs from the manifest's
    ZooError : no gate entry in the manifest, a missing or unreadable file, a wrong layout, no threshold
    """
    zoo_dir = Path(zoo_dir)
    man = load_manifest(zoo_dir) if manifest is None else manifest
    entry = man.get(FRAME_OOD_KEY)
    if not isinstance(entry, dict) or not {"file", "sha256"} <= set(entry):
        raise ZooError(f"{zoo_dir / 'manifest.json'}: no frame OOD gate entry '{FRAME_OOD_KEY}' "
                       "(fit one: python -m deepmp_edge.bench.frame_gate)")
    path = zoo_dir / str(entry["file"])
    if not path.is_file():
        raise ZooError(f"{path}: missing")
    actual = sha256_file(path)
    if actual != entry["sha256"]:
        raise TamperedModelError(path, str(entry["sha256"]), actual)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        model = FrameOODModel.from_arrays(arrays)
    except (OSError, ValueError) as exc:
        raise ZooError(f"{path}: unreadable frame OOD statistics ({exc})") from None
    if model.threshold is None:
        raise ZooError(f"{path}: the frame OOD statistics have no threshold (not calibrated)")
    return FrameGate(model, dict(entry))


def check_frame(zoo_dir: str | Path, rgb: np.ndarray, depth: np.ndarray, who: str = "") -> float:
    """The frame's score under the gate of ``zoo_dir``, or :class:`FrameOutOfDistribution`.

    Loads and checks the gate on every call (for scripts and single frames); the planner holds
    its gate instead (:meth:`deepmp_edge.planning.planner.Planner.frame_gate`) and judges each
    frame once, in ``Planner.perceive``.
    """
    return load_frame_gate(zoo_dir).check(rgb, depth, who)


def write_frame_gate(zoo_dir: str | Path, model: FrameOODModel, info: dict | None = None,
                     name: str = FRAME_OOD_FILE) -> dict:
    """Write the statistics file into ``zoo_dir`` and its entry into the manifest (read without
    the signature check; the signature is stale afterwards: re-sign the zoo). Returns the entry."""
    if model.threshold is None:
        raise ValueError("model: calibrate it first (no threshold)")
    zoo_dir = Path(zoo_dir)
    buf = io.BytesIO()
    np.savez(buf, **model.to_arrays())
    path = zoo_dir / name
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    manifest = load_manifest(zoo_dir, check_signature=False)
    entry = {"file": name, "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
             "threshold": float(model.threshold), "quantile": float(model.config.quantile),
             "n_fit": int(model.n_fit), "n_val": int(model.n_val), **(info or {})}
    manifest[FRAME_OOD_KEY] = entry
    write_json(zoo_dir / "manifest.json", dict(manifest, models=dict(sorted(manifest["models"].items()))))
    return entry
