"""The torch-free runtime side of the model zoo: manifest, integrity, onnxruntime sessions.

``zoo/manifest.json`` is ``{"format": 1, "models": {model_id: card}}``; each card names its
``.onnx`` file and golden file with their sha256. :func:`load_model` checks the file's sha256
against the card before onnxruntime ever parses it (a mismatch raises
:class:`TamperedModelError`), refuses a model built for another preprocessing version, and
creates one CPU session (:func:`session_options`) reused for every call. The manifest may name a
model's runtime graph (``manifest["runtime_graphs"][model_id]``, built by
:mod:`deepmp_edge.io.zoo_runtime`: the same model with an exact rewrite onnxruntime cannot make
itself); it is used, sha-checked the same way, only while it was built from the card's own
``.onnx`` (``source_sha256``).
:func:`verify_model` re-runs the golden inputs and compares with the golden outputs.

Nothing here imports torch (a test checks it).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import msgspec
import numpy as np

from deepmp_edge.core.preprocess import PREPROCESS_VERSION, image_tensor
from deepmp_edge.core.errors import InputError, Refusal
from deepmp_edge.io import signing as _signing

__all__ = [
    "ZOO_DIR",
    "TASK_MODELS",
    "TASK_DATASET",
    "MANIFEST_FORMAT",
    "GOLDEN_TOL",
    "ZooError",
    "TamperedModelError",
    "UntrustedZooError",
    "ZooModel",
    "VerifyResult",
    "sha256_file",
    "within_tolerance",
    "load_manifest",
    "load_model",
    "runtime_record",
    "load_golden",
    "session_options",
    "verify_model",
    "embedded_card",
]

#: The committed zoo: the package data ``deepmp_edge.zoo`` (``zoo/`` in a source checkout, inside
#: the wheel after ``pip install``); the environment variable ``DEEPMP_EDGE_ZOO`` overrides it.
ZOO_DIR = Path(os.environ.get("DEEPMP_EDGE_ZOO") or str(importlib.resources.files("deepmp_edge.zoo")))
MANIFEST_FORMAT = 1
#: The models of each task (the paper's Fig. 2; its WPP table has no FC or PointNet): ids are
#: ``<model>-<task>``.
TASK_MODELS = {"rtp": ("cnn", "cnn_residual", "fc", "pointnet", "ddmp"), "wpp": ("cnn", "cnn_residual", "ddmp")}
#: The dataset (``deepmp_edge.sim.generate`` name) each task trains on.
TASK_DATASET = {"rtp": "rtp-rgbd", "wpp": "wpp"}
#: Largest difference allowed between a run and the golden outputs: absolute for outputs of
#: magnitude up to 1 (weights, trajectories in rad, OOD scores), relative to the output's largest
#: magnitude beyond (d-DMP forcing weights reach several hundred, where one float32 ulp is
#: already above 1e-5), see :func:`within_tolerance`.
GOLDEN_TOL = 1e-5

_CARD_KEYS = ("file", "sha256", "inputs", "outputs", "golden", "model", "task")


class ZooError(Refusal):
    """The zoo is missing, malformed, or a model cannot be used (wrong inputs, version)."""


class ZooNotFoundError(InputError, ZooError):
    """The folder named as the zoo holds no (readable) manifest: the caller's mistake (an
    InputError first: exit 2 from every command alike), still a ZooError to its callers."""


class UntrustedZooError(ZooError, _signing.UntrustedZooError):
    """The manifest is unsigned, signed by an untrusted key, or changed after signing
    (:func:`deepmp_edge.io.signing.check_manifest_signature`)."""


class TamperedModelError(ZooError):
    """A zoo file's sha256 differs from the manifest's.

    Attributes
    ----------
    path : Path
    expected, actual : str
        Hex digests.
    """

    def __init__(self, path: Path, expected: str, actual: str) -> None:
        super().__init__(f"{path}: sha256 {actual[:12]}... does not match the manifest's {expected[:12]}...")
        self.path, self.expected, self.actual = Path(path), expected, actual


def within_tolerance(diff: float, reference: np.ndarray, tol: float = GOLDEN_TOL) -> bool:
    """Whether a max abs difference ``diff`` from ``reference`` is within ``tol`` x max(1, max|reference|)."""
    scale = max(1.0, float(np.max(np.abs(reference)))) if np.size(reference) else 1.0
    return bool(diff <= tol * scale)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(zoo_dir: str | Path = ZOO_DIR, check_signature: bool = True) -> dict:
    """Read and check ``zoo_dir/manifest.json`` and its Ed25519 signature.

    Parameters
    ----------
    check_signature : bool
        Require ``manifest.sig.json`` by a trusted key (:mod:`deepmp_edge.io.signing`: the
        project's key or one named by ``$DEEPMP_EDGE_ZOO_KEY``). Only the zoo writers (export,
        ``zoo sign``) read a manifest without it.

    Returns
    -------
    dict ``{"format": 1, "models": {model_id: card}}``

    Raises
    ------
    UntrustedZooError
        Unsigned, signed by an untrusted key, or changed after signing.
    ZooError
        Missing file, invalid JSON, unknown format or a card without the required keys.
    """
    path = Path(zoo_dir) / "manifest.json"
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ZooNotFoundError(f"{path}: no manifest (build the zoo with `deepmp-edge export`)") from None
    except OSError as exc:
        raise ZooNotFoundError(f"{path}: unreadable manifest ({exc})") from None
    if check_signature:
        try:
            _signing.check_manifest_signature(zoo_dir, data)
        except _signing.UntrustedZooError as exc:
            raise UntrustedZooError(str(exc)) from None
    try:
        manifest = json_loads(data)
    except ValueError as exc:
        raise ZooError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ZooError(f"{path}: expected format {MANIFEST_FORMAT}, got {manifest.get('format') if isinstance(manifest, dict) else type(manifest).__name__}")
    models = manifest.get("models")
    if not isinstance(models, dict):
        raise ZooError(f"{path}: 'models' must be an object")
    for mid, card in models.items():
        missing = [k for k in _CARD_KEYS if not isinstance(card, dict) or k not in card]
        if missing:
            raise ZooError(f"{path}: model {mid!r} lacks {', '.join(missing)}")
    return manifest


def json_loads(data: bytes) -> object:
    """``json.loads(data)``, the same objects, decoded by msgspec where it can (the manifest is
    ~1 MB of JSON, read twice by a cold plan: 4 ms instead of 25-45 ms each). msgspec's floats
    are the correctly rounded ones as CPython's (``tests/io/test_zoo_json.py``), a repeated key
    keeps its last value alike; what msgspec refuses and ``json`` takes (NaN, Infinity, 1e400,
    lone surrogates, UTF-16/32 or a BOM) goes to ``json.loads``, so its result or its
    ``ValueError`` is the one ``json.loads`` gives."""
    try:
        return msgspec.json.decode(data)
    except msgspec.DecodeError:
        return json.loads(data)


def _card(model_id: str, zoo_dir: Path) -> dict:
    models = load_manifest(zoo_dir)["models"]
    if model_id not in models:
        raise ZooError(f"model: {model_id!r} is not in the zoo (have {', '.join(sorted(models)) or 'none'})")
    return models[model_id]


def _checked_file(zoo_dir: Path, name: str, expected: str) -> Path:
    path = Path(zoo_dir) / name
    if not path.is_file():
        raise ZooError(f"{path}: missing")
    actual = sha256_file(path)
    if actual != expected:
        raise TamperedModelError(path, expected, actual)
    return path


def session_options(threads: int | None = None):
    """onnxruntime options for the robot PC (a few cores shared with the safety stage).

    Graph optimisation ALL (constant folding, Conv+BN/activation fusion, layout transforms), one
    sequential inter-op thread, ``threads`` intra-op threads (onnxruntime's default, one per
    physical core, when None), no spin-waiting between operators (an idle spinning thread takes
    a core the safety stage needs; measured on 2 loaded cores it was slower, not faster), the
    CPU memory arena and memory-pattern planning on (every call has the same shapes, so buffers
    are planned once and reused). Denormals are not flushed to zero: onnxruntime sets the flush
    and denormals-are-zero bits of the calling thread, which stay set after the call, so every
    later float operation of the process (the safety stage, the plan reader) would see
    subnormals as 0, depending on whether a model had run before; keeping them cost nothing
    measurable (1.004x [0.98, 1.03], ``bench latency``'s option sweep).
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.inter_op_num_threads = 1
    if threads is not None:
        if int(threads) < 1:
            raise ZooError(f"threads: expected >= 1, got {threads}")
        opts.intra_op_num_threads = int(threads)
    opts.enable_cpu_mem_arena = True
    opts.enable_mem_pattern = True
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    opts.add_session_config_entry("session.set_denormal_as_zero", "0")  # see the docstring
    return opts


class ZooModel:
    """One zoo model with its onnxruntime session (created once).

    Attributes
    ----------
    model_id : str
    card : dict
        The manifest card.
    input_names, output_names : list of str
    graph : str
        ``'runtime'`` when the session runs the card's runtime graph, ``'file'`` for the model's own.
    """

    def __init__(self, model_id: str, card: dict, path: Path, threads: int | None = None, graph: str = "file") -> None:
        import onnxruntime as ort

        self.model_id, self.card, self.path, self.graph = model_id, card, Path(path), graph
        opts = session_options(threads)
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own error types for bad graphs
            raise ZooError(f"{path}: onnxruntime cannot load it ({exc})") from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        declared = [i["name"] for i in card["inputs"]]
        if declared != self.input_names:
            raise ZooError(f"{path}: graph inputs {self.input_names} differ from the card's {declared}")
        self._shapes = {i["name"]: tuple(i["shape"]) for i in card["inputs"]}

    def __repr__(self) -> str:
        return f"ZooModel({self.model_id!r}, inputs={self.input_names}, outputs={self.output_names})"

    def _feed(self, name: str, value: object) -> np.ndarray:
        want = self._shapes[name]  # first entry is the batch axis ("batch")
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise ZooError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
        if arr.ndim == len(want) - 1:
            arr = arr[None]
        if arr.ndim != len(want) or tuple(arr.shape[1:]) != tuple(want[1:]):
            raise ZooError(f"{name}: expected shape (B, {', '.join(map(str, want[1:]))}), got {np.shape(value)}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.all(np.isfinite(arr)):
            raise ZooError(f"{name}: contains NaN or infinite values")
        return arr

    def run(self, **inputs: np.ndarray | None) -> dict[str, np.ndarray]:
        """Run the graph on preprocessed inputs.

        Parameters
        ----------
        image : array, shape (B, 3, 256, 256), float32 in [0, 1] (:func:`preprocess.image_tensor`)
        target : array, shape (B, 2) (WPP models; :func:`preprocess.target_tensor`)
        points : array, shape (B, 1024, 3) (PointNet; :func:`preprocess.point_cloud`)
        start : array, shape (B, 7) (d-DMP: the start joint state)

        A single sample may omit the batch axis. Inputs the model does not use must be None.

        Returns
        -------
        dict output name -> array: ``weights`` (B, 7 N) or ``dmp_params`` (B, 182),
        ``trajectory`` (B, 150, 7), ``ood_score`` (B,)
        """
        unknown = [k for k, v in inputs.items() if v is not None and k not in self.input_names]
        if unknown:
            raise ZooError(f"{self.model_id}: does not take input(s) {', '.join(unknown)} (takes {', '.join(self.input_names)})")
        missing = [n for n in self.input_names if inputs.get(n) is None]
        if missing:
            raise ZooError(f"{self.model_id}: missing input(s) {', '.join(missing)}")
        feed = {n: self._feed(n, inputs[n]) for n in self.input_names}
        sizes = {len(v) for v in feed.values()}
        if len(sizes) != 1:
            raise ZooError(f"{self.model_id}: inputs disagree on the batch size ({sorted(sizes)})")
        return dict(zip(self.output_names, self.session.run(self.output_names, feed)))


def runtime_record(model_id: str, manifest: dict) -> dict | None:
    """The runtime graph record of ``model_id`` (``manifest["runtime_graphs"][model_id]``) when it
    was built from the card's own model file (``source_sha256`` = the card's ``sha256``), else None.
    The records sit beside the cards, not in them: a card is also embedded in its ``.onnx``."""
    rec = (manifest.get("runtime_graphs") or {}).get(model_id) if isinstance(manifest.get("runtime_graphs"), dict) else None
    card = manifest["models"].get(model_id)
    ok = card is not None and isinstance(rec, dict) and all(isinstance(rec.get(k), str) for k in ("file", "sha256", "source_sha256"))
    return rec if ok and rec["source_sha256"] == card["sha256"] else None


def load_model(model_id: str, zoo_dir: str | Path = ZOO_DIR, threads: int | None = None, runtime: bool = True) -> ZooModel:
    """Check and open one zoo model.

    Parameters
    ----------
    runtime : bool
        Run the model's runtime graph when the manifest has a current one (:func:`runtime_record`);
        False: always the model's own file.

    Raises
    ------
    TamperedModelError
        The ``.onnx`` file's or (when used) the runtime graph's sha256 differs from the manifest's
        (both checked before parsing).
    ZooError
        Unknown id, missing file, another preprocessing version, or an unloadable graph.
    """
    zoo_dir = Path(zoo_dir)
    manifest = load_manifest(zoo_dir)
    if model_id not in manifest["models"]:
        raise ZooError(f"model: {model_id!r} is not in the zoo (have {', '.join(sorted(manifest['models'])) or 'none'})")
    card = manifest["models"][model_id]
    rec = runtime_record(model_id, manifest) if runtime else None
    path = _checked_file(zoo_dir, card["file"], card["sha256"])  # always: a tampered model file is refused either way
    if rec is not None:
        path = _checked_file(zoo_dir, rec["file"], rec["sha256"])
    version = card.get("preprocess_version")
    if version != PREPROCESS_VERSION:
        raise ZooError(f"{model_id}: built for preprocessing version {version}, this runtime has {PREPROCESS_VERSION}")
    return ZooModel(model_id, card, path, threads, graph="file" if rec is None else "runtime")


def load_golden(card: dict, zoo_dir: str | Path = ZOO_DIR) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Golden inputs and outputs of a card, sha256-checked.

    The golden file is an ``.npz`` with ``in_<name>`` and ``out_<name>`` arrays; the image is
    stored as uint8 RGB (G, 256, 256, 3) and turned into the network input by
    :func:`preprocess.image_tensor`.
    """
    path = _checked_file(Path(zoo_dir), card["golden"]["file"], card["golden"]["sha256"])
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    inputs = {k[3:]: v for k, v in arrays.items() if k.startswith("in_")}
    outputs = {k[4:]: v for k, v in arrays.items() if k.startswith("out_")}
    if "image" in inputs and inputs["image"].dtype == np.uint8:
        inputs["image"] = image_tensor(inputs["image"])
    return inputs, outputs


@dataclass
class VerifyResult:
    """Outcome of :func:`verify_model` for one model.

    Attributes
    ----------
    model_id : str
    ok : bool
    sha256_ok : bool
        Model and golden files match the manifest.
    golden_max_abs : float or None
        Largest |onnxruntime - golden| over all outputs (None when it could not run); each output
        must be within :func:`within_tolerance`.
    torch_max_abs : float or None
        Largest |onnxruntime - torch checkpoint| (filled by the CLI when torch is present).
    message : str
    """

    model_id: str
    ok: bool
    sha256_ok: bool
    golden_max_abs: float | None
    torch_max_abs: float | None = None
    message: str = "ok"

    def to_dict(self) -> dict:
        return asdict(self)


def verify_model(model_id: str, zoo_dir: str | Path = ZOO_DIR, tol: float = GOLDEN_TOL) -> VerifyResult:
    """sha256 of the model and golden files, then the golden inputs through onnxruntime (through
    the runtime graph where the card has a current one, whose sha256 is checked too).

    Never raises for a bad model: the result says what failed.
    """
    zoo_dir = Path(zoo_dir)
    try:
        card = _card(model_id, zoo_dir)
        model = load_model(model_id, zoo_dir)  # checks the model file and its runtime graph
        inputs, expected = load_golden(card, zoo_dir)
    except TamperedModelError as exc:
        return VerifyResult(model_id, False, False, None, message=f"tampered: {exc}")
    except ZooError as exc:
        return VerifyResult(model_id, False, True, None, message=str(exc))
    try:
        got = model.run(**{n: inputs.get(n) for n in model.input_names})
    except ZooError as exc:
        return VerifyResult(model_id, False, True, None, message=f"golden inputs: {exc}")
    worst, bad = 0.0, []
    for name, ref in expected.items():
        if name not in got or got[name].shape != ref.shape:
            bad.append(f"{name} missing or of shape {getattr(got.get(name), 'shape', None)}")
            continue
        diff = float(np.max(np.abs(got[name].astype(np.float64) - ref))) if ref.size else 0.0
        worst = max(worst, diff)
        if not within_tolerance(diff, ref, tol):
            bad.append(f"{name} differs by {diff:.2e} (tolerance {tol:.0e} x max(1, max|{name}|))")
    if bad:
        return VerifyResult(model_id, False, True, worst, message="golden mismatch: " + "; ".join(bad))
    card_problem = _embedded_card_problem(model, card)
    if card_problem:
        return VerifyResult(model_id, False, True, worst, message=card_problem)
    return VerifyResult(model_id, True, True, worst)


def embedded_card(model: ZooModel) -> dict | None:
    """The card a model's ``.onnx`` carries in ``metadata_props`` (``deepmp_edge.card``), or None."""
    text = model.session.get_modelmeta().custom_metadata_map.get("deepmp_edge.card")
    try:
        return None if text is None else json.loads(text)
    except ValueError:
        return None


def _embedded_card_problem(model: ZooModel, card: dict) -> str | None:
    """Why the file's own card disagrees with the manifest's (None when it agrees)."""
    inside = embedded_card(model)
    if inside is None:
        return "the .onnx carries no readable card (metadata_props deepmp_edge.card)"
    expected = json.loads(json.dumps({k: v for k, v in card.items() if k not in ("sha256", "size_bytes")}))
    differ = sorted(k for k in set(inside) | set(expected) if inside.get(k) != expected.get(k))
    return f"the card inside the .onnx differs from the manifest's in {', '.join(differ)}" if differ else None
