"""The baselines a roboticist would pick instead of a deep-MP network (numpy, OpenCV, onnxruntime).

``mean``
    The mean ProMP of the training split: one trajectory for every scene (a plain ProMP without
    vision).
``nearest``
    Nearest neighbour in bottleneck space: copy the (ProMP-reconstructed) training trajectory
    whose autoencoder bottleneck is closest in Euclidean distance to the test image's. The
    bottleneck is read out of a zoo ONNX graph (the encoder's last max-pool, shape
    (B, 3, 32, 32)); without the ``onnx`` package, or when the graph has no such tensor, the
    image area-downsampled to 32x32x3 stands in for it (same size) and :attr:`Encoder.kind`
    says so.
``classical``
    No learning: :func:`deepmp_edge.planning.perception.detect_nipple` in the RGB-D frame (for WPP also
    :func:`deepmp_edge.planning.perception.detect_target_disk` in the 256x256 image, back-projected with the
    home frame's depth), :func:`deepmp_edge.core.robot.inverse_kinematics` for the contact pose
    (tactile z axis pointing down), and a minimum-jerk joint-space motion from the start state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import Intrinsics, backproject, transform_points
from deepmp_edge.core.geometry import min_jerk_motion
from deepmp_edge.planning.perception import DetectionError, detect_nipple, detect_target_disk
from deepmp_edge.core.preprocess import IMAGE_SIZE, image_tensor
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME, IKError, inverse_kinematics
from deepmp_edge.core.validate import as_array

__all__ = [
    "APPROACH_AXIS",
    "ClassicalFailure",
    "Encoder",
    "find_bottleneck",
    "mean_promp",
    "nearest_neighbour",
    "classical_rtp",
    "classical_wpp",
    "disk_position",
]

#: Direction of the tactile contact frame's z axis at the contact (straight down, as the planner).
APPROACH_AXIS = np.array([0.0, 0.0, -1.0])
BOTTLENECK_SHAPE = (3, 32, 32)


class ClassicalFailure(RuntimeError):
    """The classical pipeline found no phantom / disk, or IK found no contact pose."""


def mean_promp(train_weights: np.ndarray, n: int) -> np.ndarray:
    """The training split's mean weights repeated for ``n`` test samples.

    Parameters
    ----------
    train_weights : array, shape (B_train, 7 N)

    Returns
    -------
    weights : array, shape (n, 7 N)
    """
    w = as_array("train_weights", train_weights, ndim=2)
    return np.repeat(w.mean(axis=0, keepdims=True), int(n), axis=0)


def find_bottleneck(model: object) -> str | None:
    """Name of the autoencoder bottleneck tensor of a zoo ONNX model, or None.

    The bottleneck is the output of the first ``MaxPool`` node (graph order) whose inferred
    shape is (batch, 3, 32, 32): the encoder's third pooling (docs/facts.md section 2).

    Parameters
    ----------
    model : onnx.ModelProto
    """
    import onnx

    inferred = onnx.shape_inference.infer_shapes(model)
    shapes = {}
    for vi in list(inferred.graph.value_info) + list(inferred.graph.output):
        dims = vi.type.tensor_type.shape.dim
        shapes[vi.name] = tuple(d.dim_value if d.HasField("dim_value") else None for d in dims)
    for node in inferred.graph.node:
        if node.op_type == "MaxPool" and shapes.get(node.output[0], ())[1:] == BOTTLENECK_SHAPE:
            return node.output[0]
    return None


class Encoder:
    """Image -> bottleneck features for the nearest-neighbour baseline.

    Parameters
    ----------
    onnx_path : path of a zoo ONNX model with an ``image`` input, or None for the downsampled
        image stand-in.

    Attributes
    ----------
    kind : str
        What the features are (written into the results).
    """

    def __init__(self, onnx_path: str | Path | None = None, threads: int | None = None) -> None:
        self._session = None
        self.kind = "image area-downsampled to 32x32x3 (no ONNX bottleneck available)"
        if onnx_path is None:
            return
        try:
            import onnx
            import onnx.utils
        except ImportError:
            self.kind += "; the onnx package is not installed"
            return
        import onnxruntime as ort

        model = onnx.load(str(onnx_path))
        name = find_bottleneck(model)
        if name is None:
            self.kind += f"; {Path(onnx_path).name} has no (3, 32, 32) MaxPool output"
            return
        sub = onnx.utils.Extractor(onnx.shape_inference.infer_shapes(model)).extract_model(["image"], [name])
        opts = ort.SessionOptions()
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
        self._session = ort.InferenceSession(sub.SerializeToString(), sess_options=opts, providers=["CPUExecutionProvider"])
        self._output = name
        self.kind = f"autoencoder bottleneck (3x32x32) read from {Path(onnx_path).name}, tensor {name!r}"

    @property
    def is_bottleneck(self) -> bool:
        return self._session is not None

    def features(self, images256: np.ndarray, chunk: int = 32) -> np.ndarray:
        """Flattened features of RGB uint8 images.

        Parameters
        ----------
        images256 : array, shape (B, 256, 256, 3), uint8 (WPP images with the target disk drawn)

        Returns
        -------
        features : array, shape (B, 3072), float32
        """
        import cv2

        imgs = np.asarray(images256)
        if imgs.ndim != 4 or imgs.shape[1:] != (IMAGE_SIZE, IMAGE_SIZE, 3):
            raise ValueError(f"images256: expected shape (B, 256, 256, 3), got {imgs.shape}")
        out = []
        for s in range(0, len(imgs), chunk):
            part = imgs[s : s + chunk]
            if self._session is not None:
                z = self._session.run([self._output], {"image": image_tensor(part)})[0]
            else:
                small = np.stack([cv2.resize(im, BOTTLENECK_SHAPE[1:], interpolation=cv2.INTER_AREA) for im in part])
                z = small.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
            out.append(z.reshape(len(part), -1))
        return np.concatenate(out) if out else np.zeros((0, int(np.prod(BOTTLENECK_SHAPE))), np.float32)


def nearest_neighbour(train_features: np.ndarray, test_features: np.ndarray, train_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copy the weights of the closest training sample (Euclidean distance in feature space).

    Parameters
    ----------
    train_features : array, shape (B_train, D)
    test_features : array, shape (B, D)
    train_weights : array, shape (B_train, 7 N)

    Returns
    -------
    weights : array, shape (B, 7 N)
    index : array of int, shape (B,), the chosen training sample of each test sample
    """
    a = as_array("train_features", train_features, ndim=2)
    b = as_array("test_features", test_features, shape=(None, a.shape[1]))
    w = as_array("train_weights", train_weights, shape=(len(a), None))
    # squared distances, (B, B_train): |b|^2 - 2 b.a + |a|^2
    d2 = (b**2).sum(1)[:, None] - 2.0 * b @ a.T + (a**2).sum(1)[None, :]
    idx = np.argmin(d2, axis=1)
    return w[idx], idx


def _contact_pose(position: np.ndarray, q0: np.ndarray) -> np.ndarray:
    try:
        return inverse_kinematics(position, axis=APPROACH_AXIS, q0=q0)
    except IKError as exc:
        raise ClassicalFailure(f"ik: {exc}") from None


def classical_rtp(
    rgb: np.ndarray, depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray, config: ProMPConfig, start: np.ndarray = HOME
) -> tuple[np.ndarray, np.ndarray]:
    """Home -> detected nipple: detection, back-projection, IK, minimum-jerk joint motion.

    Parameters
    ----------
    rgb : array, shape (H, W, 3), uint8; depth : array, shape (H, W), metres
    config : ProMPConfig (its ``n_samples`` sets T)

    Returns
    -------
    trajectory : array, shape (T, 7); nipple : array (3,), detected position, base frame

    Raises
    ------
    ClassicalFailure
    """
    try:
        det = detect_nipple(rgb, depth, intr, extrinsics)
    except DetectionError as exc:
        raise ClassicalFailure(f"detection: {exc}") from None
    goal = _contact_pose(det.position, start)
    return min_jerk_motion(start, goal, config.n_samples), det.position


def disk_position(image256: np.ndarray, depth: np.ndarray, intr: Intrinsics, extrinsics: np.ndarray) -> np.ndarray:
    """Base-frame point under the brown target disk of a 256x256 image, from the home depth.

    The disk's pixel is scaled to the depth image's resolution and back-projected with the
    median valid depth in a 5x5 window.

    Raises
    ------
    ClassicalFailure
    """
    try:
        uv256 = detect_target_disk(image256)
    except DetectionError as exc:
        raise ClassicalFailure(f"target disk: {exc}") from None
    scale = np.array([intr.width / IMAGE_SIZE, intr.height / IMAGE_SIZE])
    uv = (uv256 + 0.5) * scale - 0.5  # inverse of Intrinsics.scaled (the 256x256 network image)
    u, v = int(round(uv[0])), int(round(uv[1]))
    win = np.asarray(depth)[max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3]
    valid = win[win > 0]
    if valid.size == 0:
        raise ClassicalFailure(f"target disk: no valid depth at pixel ({u}, {v})")
    cam = backproject(uv[None], np.array([float(np.median(valid))]), intr)
    return transform_points(extrinsics, cam)[0]


def classical_wpp(
    image256: np.ndarray,
    home_rgb: np.ndarray,
    home_depth: np.ndarray,
    intr: Intrinsics,
    extrinsics: np.ndarray,
    config: ProMPConfig,
    start: np.ndarray | None = None,
) -> np.ndarray:
    """Nipple -> detected target disk: minimum-jerk joint motion to the IK pose over the disk.

    Parameters
    ----------
    image256 : array, shape (256, 256, 3), uint8 with the target disk drawn
    home_rgb, home_depth : the RGB-D frame at the home pose (the start pose is found from it
        when ``start`` is None: IK onto the detected nipple)
    start : array (7,), optional, the robot's state at the nipple

    Returns
    -------
    trajectory : array, shape (T, 7)

    Raises
    ------
    ClassicalFailure
    """
    if start is None:
        try:
            det = detect_nipple(home_rgb, home_depth, intr, extrinsics)
        except DetectionError as exc:
            raise ClassicalFailure(f"detection: {exc}") from None
        start = _contact_pose(det.position, HOME)
    goal = _contact_pose(disk_position(image256, home_depth, intr, extrinsics), start)
    return min_jerk_motion(start, goal, config.n_samples)

