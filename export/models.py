"""PyTorch networks of the model zoo (the paper's Fig. 2), and the exported graph around them.

Every network reads the frozen autoencoder bottleneck (B, 3, 32, 32) of the preprocessed image
(:func:`deepmp_edge.core.preprocess.image_tensor`), except PointNet, which reads the point cloud
(:func:`deepmp_edge.core.preprocess.point_cloud`). :class:`ZooGraph` wraps one head with its frozen
autoencoder and the constant output map (ProMP basis matrix or DMP rollout map), so the ONNX
graph goes from preprocessed inputs to ``weights``/``dmp_params``, ``trajectory`` and
``ood_score`` in one piece.

Departures from the reference (also written into each model card, see :data:`DEPARTURES`):
ReLU activations and BatchNorm in the convolutional heads (the reference RTP CNN is linear apart
from pooling), a 0.9 M-parameter FC head instead of 37.5 M, PointNet of our own design (the
reference never released it), and a d-DMP trained through the DMP rollout with its outputs
scaled by training-split statistics.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from deepmp_edge.export.departures import DEPARTURES
from deepmp_edge.export.end_ik import EndIK
from deepmp_edge.export.keypoints import KeypointTrunk

__all__ = [
    "HEADS",
    "DEPARTURES",
    "Autoencoder",
    "ConvTrunk",
    "CNNHead",
    "KeypointTrunk",
    "EndIK",
    "END_SCALE",
    "FCHead",
    "PointNetHead",
    "DDMPHead",
    "ZooGraph",
    "build_head",
]

#: Head names of the zoo, in the order of the paper's tables.
HEADS = ("cnn_residual", "cnn", "fc", "pointnet", "ddmp")



class Autoencoder(nn.Module):
    """256x256x3 image -> 32x32x3 bottleneck -> 256x256x3 reconstruction (about 3.7 k parameters).

    Encoder Conv 16, 8, 3 (3x3 'same', ReLU), each followed by 2x2 max-pooling; the decoder mirrors
    it with nearest upsampling and ends in a sigmoid conv.
    """

    def __init__(self) -> None:
        super().__init__()

        def conv(cin: int, cout: int) -> nn.Conv2d:
            return nn.Conv2d(cin, cout, 3, padding=1)

        self.encoder = nn.Sequential(
            conv(3, 16), nn.ReLU(), nn.MaxPool2d(2),
            conv(16, 8), nn.ReLU(), nn.MaxPool2d(2),
            conv(8, 3), nn.ReLU(), nn.MaxPool2d(2),
        )  # fmt: skip
        self.decoder = nn.Sequential(
            conv(3, 3), nn.ReLU(), nn.Upsample(scale_factor=2, mode="nearest"),
            conv(3, 8), nn.ReLU(), nn.Upsample(scale_factor=2, mode="nearest"),
            conv(8, 16), nn.ReLU(), nn.Upsample(scale_factor=2, mode="nearest"),
            conv(16, 3), nn.Sigmoid(),
        )  # fmt: skip

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, 256, 256) in [0, 1] -> bottleneck (B, 3, 32, 32)."""
        return self.encoder(image)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (bottleneck (B, 3, 32, 32), reconstruction (B, 3, 256, 256))."""
        z = self.encoder(image)
        return z, self.decoder(z)

    @staticmethod
    def score(image: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
        """Mean squared reconstruction error per sample, shape (B,): the OOD score.

        Reduced one axis at a time (256, 256, then 3 terms) so float32 accumulation error stays
        small and torch and onnxruntime agree to well under 1e-5.
        """
        return ((reconstruction - image) ** 2).mean(dim=3).mean(dim=2).mean(dim=1)


class ConvTrunk(nn.Module):
    """Bottleneck (B, 3, 32, 32) -> 64 features: Conv 32/16/8 (pool, dropout) -> Conv 4 -> flatten."""

    def __init__(self, dropout: float = 0.25) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for cout in (32, 16, 8):
            layers += [
                nn.Conv2d(cin, cout, 3, padding=1),
                nn.BatchNorm2d(cout),
                nn.ReLU(),
                nn.MaxPool2d(2),
                nn.Dropout(dropout),
            ]
            cin = cout
        layers += [nn.Conv2d(cin, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(), nn.Flatten()]
        self.net = nn.Sequential(*layers)  # [B, 4 * 4 * 4 = 64]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


#: Scale of the end-point architecture's offsets (m): the dense layer reads (p0 - mean) / END_SCALE
#: and its end output is (end - p0) / END_SCALE.
END_SCALE = 0.05


class _Head(nn.Module):
    """Common interface: forward(features, target, start) -> raw output (B, n_out)."""

    uses_target: bool = False
    uses_points: bool = False
    uses_start: bool = False


class CNNHead(_Head):
    """CNN deep-MP (optionally residual on a constant mean, optionally with the WPP target and start).

    Parameters
    ----------
    n_out : int
        7 N ProMP weights.
    with_target : bool
        Concatenate the encoded target (B, target_dim) to the 64 features (WPP).
    target_dim : int
        Width of the target input (:func:`deepmp_edge.core.preprocess.target_width`; 2 = pixel).
    mean : array, shape (n_out,), optional
        Residual form: output = mean + network residual (a constant of the graph).
    init_bias : array, shape (n_out,), optional
        Plain form: initial value of the output layer's (learnable) bias.
    start_mean : array, shape (7,), optional
        Start-relative form (WPP): the robot's start state (B, 7) is an input, concatenated to the
        features (minus this training-split mean), and the output is ``start`` repeated over each
        joint's N weights plus ``mean`` / the learnable bias plus the residual. The basis rows sum
        to one, so that is q(t) = start + Phi (mean + residual): the network predicts the motion
        from where the robot is, which the image cannot show (the posture at the nipple).
    keypoints : int
        0: the paper's trunk only. K > 0: architecture 'keypoint', a :class:`KeypointTrunk`
        beside it whose K soft-argmax image keypoints join the dense layer's input.
    end_ik : EndIK, optional
        Architecture 'endpoint' (start-relative heads only): the start's contact position p0
        joins the dense input, a second output predicts the end point p0 + END_SCALE * o, and
        ``end_ik`` moves the weights there (:class:`deepmp_edge.export.end_ik.EndIK`).
    end_mean : array, shape (3,), optional
        Initial bias of the end output (the training split's mean (end - p0) / END_SCALE).
    p0_mean : array, shape (3,), optional
        Training-split mean start contact position (centres the p0 feature).
    """

    def __init__(
        self, n_out: int, with_target: bool = False, mean: np.ndarray | None = None, init_bias: np.ndarray | None = None,
        target_dim: int = 2, start_mean: np.ndarray | None = None, keypoints: int = 0,
        end_ik: EndIK | None = None, end_mean: np.ndarray | None = None, p0_mean: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        self.uses_target = with_target
        self.uses_start = start_mean is not None
        if end_ik is not None and not self.uses_start:
            raise ValueError("end_ik: the end-point architecture needs the start input (start-relative head)")
        self.trunk = ConvTrunk()
        self.kp = KeypointTrunk(keypoints) if keypoints > 0 else None  # architecture 'keypoint'
        self.last_keypoints: torch.Tensor | None = None  # (B, K, 2) of the last forward (auxiliary loss)
        extra = (target_dim if with_target else 0) + (7 if self.uses_start else 0) + (self.kp.n_features if self.kp else 0)
        extra += 3 if end_ik is not None else 0
        self.dense = nn.Sequential(nn.Linear(64 + extra, 64), nn.ReLU())
        self.out = nn.Linear(64, n_out)
        self.end_ik = end_ik
        self.last_goal: torch.Tensor | None = None  # (B, 3) end point of the last forward (endpoint architecture)
        self.last_raw: torch.Tensor | None = None  # (B, 7 N) its weights before the IK steps
        if end_ik is not None:
            self.end_out = nn.Linear(64, 3)
            self.end_out.weight.data.mul_(0.1)
            self.end_out.bias.data.copy_(torch.as_tensor(np.zeros(3) if end_mean is None else np.asarray(end_mean), dtype=torch.float32))
            self.register_buffer("p0_mean", torch.as_tensor(np.zeros(3) if p0_mean is None else np.asarray(p0_mean), dtype=torch.float32))
        self.residual = mean is not None
        m = np.zeros(n_out) if mean is None else np.asarray(mean, dtype=np.float64)
        self.register_buffer("mean", torch.as_tensor(m, dtype=torch.float32))
        if self.uses_start:  # only then a buffer: older checkpoints load unchanged
            self.register_buffer("start_mean", torch.as_tensor(np.asarray(start_mean), dtype=torch.float32))
        self.n_basis = n_out // 7
        if self.residual:  # start at the mean: small residual layer
            nn.init.zeros_(self.out.bias)
            self.out.weight.data.mul_(0.1)
        elif init_bias is not None:  # plain head: a learnable bias that starts at the mean
            self.out.bias.data.copy_(torch.as_tensor(np.asarray(init_bias), dtype=torch.float32))

    def forward(self, z: torch.Tensor, target: torch.Tensor | None = None, start: torch.Tensor | None = None) -> torch.Tensor:
        parts = [self.trunk(z)]
        if self.kp is not None:
            f, self.last_keypoints = self.kp(z)
            parts.append(f)
        if self.uses_target:
            parts.append(target)
        if self.uses_start:
            parts.append(start - self.start_mean)
        if self.end_ik is not None:
            p0, _ = self.end_ik.fk(start)  # [B, 3]
            parts.append((p0 - self.p0_mean) / END_SCALE)
        h = self.dense(torch.cat(parts, dim=1) if len(parts) > 1 else parts[0])
        y = self.out(h)
        if self.residual:
            y = self.mean + y
        if self.uses_start:  # joint-major weights: start_j repeated over joint j's N weights
            y = y + start.unsqueeze(2).repeat(1, 1, self.n_basis).reshape(start.shape[0], -1)
        if self.end_ik is not None:
            self.last_goal = p0 + END_SCALE * self.end_out(h)
            self.last_raw = y  # the weights before the IK steps (the training loss keeps them good too)
            y = self.end_ik(y, self.last_goal)
        return y


class FCHead(_Head):
    """FC deep-MP: flatten the bottleneck (3072) -> Dense 256 -> 128 -> 64 (BatchNorm, ReLU, dropout) -> 7 N."""

    def __init__(self, n_out: int, dropout: float = 0.25, init_bias: np.ndarray | None = None) -> None:
        super().__init__()
        widths = (3 * 32 * 32, 256, 128, 64)
        layers: list[nn.Module] = [nn.Flatten()]
        for a, b in zip(widths[:-1], widths[1:]):
            # without BatchNorm the ReLU stack died on the RTP data (a constant output, val RMSE
            # equal to the mean predictor's); with it the head learns
            layers += [nn.Linear(a, b), nn.BatchNorm1d(b), nn.ReLU(), nn.Dropout(dropout)]
        out = nn.Linear(widths[-1], n_out)
        if init_bias is not None:  # a learnable bias that starts at the mean
            out.bias.data.copy_(torch.as_tensor(np.asarray(init_bias), dtype=torch.float32))
        layers.append(out)
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


#: Fixed normalisation of base-frame point clouds (metres): roughly the centre and half-size of
#: :data:`deepmp_edge.core.preprocess.CLOUD_BOX`.
POINT_CENTRE = (0.5, -0.075, 0.1)
POINT_SCALE = 0.3


class PointNetHead(_Head):
    """PointNet deep-MP: points (B, P, 3) -> shared MLP -> max pool -> Dense -> mean + residual."""

    uses_points = True

    def __init__(self, n_out: int, mean: np.ndarray) -> None:
        super().__init__()
        chans = (3, 32, 64, 128)
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv1d(a, b, 1), nn.BatchNorm1d(b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.dense = nn.Sequential(
            nn.Linear(chans[-1], 64), nn.ReLU(), nn.Dropout(0.25), nn.Linear(64, 64), nn.ReLU()
        )
        self.out = nn.Linear(64, n_out)
        nn.init.zeros_(self.out.bias)
        self.out.weight.data.mul_(0.1)
        self.register_buffer("centre", torch.tensor(POINT_CENTRE, dtype=torch.float32))
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        p = ((points - self.centre) / POINT_SCALE).transpose(1, 2)  # [B, 3, P]
        g = self.mlp(p).amax(dim=2)  # [B, 128] global feature
        return self.mean + self.out(self.dense(g))


class DDMPHead(_Head):
    """d-DMP baseline: CNN trunk -> 182 DMP parameters = mean + std * network output.

    Parameters
    ----------
    n_out : int
        7 + 7 K DMP parameters (:func:`deepmp_edge.core.dmp.pack` layout).
    mean, std : array, shape (n_out,)
        Training-split statistics of the demos' DMP fits.
    with_target : bool
        Concatenate the WPP target pixel to the features.
    """

    uses_start = True

    def __init__(self, n_out: int, mean: np.ndarray, std: np.ndarray, with_target: bool = False,
                 target_dim: int = 2) -> None:
        super().__init__()
        self.uses_target = with_target
        self.trunk = ConvTrunk()
        self.dense = nn.Sequential(nn.Linear(64 + (target_dim if with_target else 0), 64), nn.ReLU())
        self.out = nn.Linear(64, n_out)
        nn.init.zeros_(self.out.bias)
        self.out.weight.data.mul_(0.1)
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32))

    def forward(self, z: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
        f = self.trunk(z)
        if self.uses_target:
            f = torch.cat([f, target], dim=1)
        return self.mean + self.std * self.out(self.dense(f))


class ProMPMap(nn.Module):
    """Weights (B, 7 N) -> trajectory (B, T, 7) through a constant basis matrix Phi (T, N)."""

    def __init__(self, phi: np.ndarray, n_joints: int = 7) -> None:
        super().__init__()
        self.n_joints = n_joints
        self.register_buffer("phi_t", torch.as_tensor(np.asarray(phi).T.copy(), dtype=torch.float32))

    def forward(self, weights: torch.Tensor) -> torch.Tensor:
        w = weights.reshape(weights.shape[0], self.n_joints, -1)  # [B, 7, N]
        return torch.matmul(w, self.phi_t).transpose(1, 2)  # [B, 7, T] -> [B, T, 7]


class DMPMap(nn.Module):
    """(start (B, 7), params (B, 7 + 7 K)) -> trajectory (B, T, 7) through the rollout map L (T, 2 + K)."""

    def __init__(self, lmap: np.ndarray, n_joints: int = 7) -> None:
        super().__init__()
        self.n_joints = n_joints
        lm = np.asarray(lmap)
        self.register_buffer("l_start", torch.as_tensor(lm[:, 0].copy(), dtype=torch.float32))
        self.register_buffer("l_goal", torch.as_tensor(lm[:, 1].copy(), dtype=torch.float32))
        self.register_buffer("l_w_t", torch.as_tensor(lm[:, 2:].T.copy(), dtype=torch.float32))

    def forward(self, start: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        j = self.n_joints
        goal = params[:, :j]  # [B, 7]
        w = params[:, j:].reshape(params.shape[0], j, -1)  # [B, 7, K]
        forced = torch.matmul(w, self.l_w_t).transpose(1, 2)  # [B, T, 7]
        return forced + start[:, None, :] * self.l_start[None, :, None] + goal[:, None, :] * self.l_goal[None, :, None]


class ZooGraph(nn.Module):
    """The exported graph: frozen autoencoder + head + constant trajectory map.

    Inputs (in this order, only those the head uses): image (B, 3, 256, 256), target (B, 2),
    points (B, P, 3), start (B, 7). Outputs: (weights or dmp_params, trajectory (B, T, 7),
    ood_score (B,)).
    """

    def __init__(self, ae: Autoencoder, head: _Head, traj_map: nn.Module) -> None:
        super().__init__()
        self.ae = ae
        self.head = head
        self.traj_map = traj_map

    @property
    def input_names(self) -> list[str]:
        names = ["image"]
        if self.head.uses_target:
            names.append("target")
        if self.head.uses_points:
            names.append("points")
        if self.head.uses_start:
            names.append("start")
        return names

    @property
    def output_names(self) -> list[str]:
        return ["dmp_params" if isinstance(self.head, DDMPHead) else "weights", "trajectory", "ood_score"]

    def predict(
        self,
        z: torch.Tensor | None,
        target: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        start: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Head output and trajectory from the bottleneck ``z`` (training path, AE bypassed)."""
        if self.head.uses_points:
            out = self.head(points)
        elif isinstance(self.head, CNNHead):
            out = self.head(z, target, start)
        elif isinstance(self.head, DDMPHead):
            out = self.head(z, target)
        else:
            out = self.head(z)
        traj = self.traj_map(start, out) if isinstance(self.traj_map, DMPMap) else self.traj_map(out)
        return out, traj

    def forward(self, image: torch.Tensor, *extra: torch.Tensor) -> tuple[torch.Tensor, ...]:
        named = dict(zip(self.input_names[1:], extra))
        z, recon = self.ae(image)
        out, traj = self.predict(z, named.get("target"), named.get("points"), named.get("start"))
        return out, traj, Autoencoder.score(image, recon)


def build_head(
    name: str,
    task: str,
    n_out: int,
    mean: np.ndarray | None = None,
    std: np.ndarray | None = None,
    target_dim: int = 2,
    start_mean: np.ndarray | None = None,
    keypoints: int = 0,
    end_ik: EndIK | None = None,
    end_mean: np.ndarray | None = None,
    p0_mean: np.ndarray | None = None,
) -> _Head:
    """The head ``name`` for ``task`` ('rtp' or 'wpp').

    ``mean`` is the training-split mean output (ProMP weights, or DMP parameters for d-DMP):
    the constant of the residual forms, the initial bias of the plain ones; ``std`` scales the
    d-DMP outputs; ``start_mean`` (WPP CNN heads only) makes the head start-relative
    (:class:`CNNHead`), ``mean`` then being the mean of the weights minus the repeated start;
    ``keypoints`` > 0 (CNN heads) adds the soft-argmax keypoint trunk (:class:`KeypointTrunk`);
    ``end_ik`` (start-relative WPP CNN heads) the end-point architecture (:class:`CNNHead`).
    """
    wpp = task == "wpp"
    if keypoints and name not in ("cnn", "cnn_residual"):
        raise ValueError(f"{name}: the keypoint architecture is for the cnn and cnn_residual heads")
    if end_ik is not None and (name not in ("cnn", "cnn_residual") or not wpp or start_mean is None):
        raise ValueError(f"{name}: the end-point architecture is for start-relative WPP cnn and cnn_residual heads")
    ends = {"end_ik": end_ik, "end_mean": end_mean, "p0_mean": p0_mean}
    if name == "cnn":
        return CNNHead(n_out, with_target=wpp, init_bias=mean, target_dim=target_dim, start_mean=start_mean if wpp else None,
                       keypoints=keypoints, **ends)
    if name == "cnn_residual":
        if mean is None:
            raise ValueError("cnn_residual: needs the training-split mean weights")
        return CNNHead(n_out, with_target=wpp, mean=mean, target_dim=target_dim, start_mean=start_mean if wpp else None,
                       keypoints=keypoints, **ends)
    if name == "fc":
        if wpp:
            raise ValueError("fc: only trained for the rtp task")
        return FCHead(n_out, init_bias=mean)
    if name == "pointnet":
        if wpp:
            raise ValueError("pointnet: only trained for the rtp task")
        if mean is None:
            raise ValueError("pointnet: needs the training-split mean weights")
        return PointNetHead(n_out, mean)
    if name == "ddmp":
        if mean is None or std is None:
            raise ValueError("ddmp: needs the training-split DMP parameter mean and std")
        return DDMPHead(n_out, mean, std, with_target=wpp, target_dim=target_dim)
    raise ValueError(f"model: expected one of {', '.join(HEADS)}, got {name!r}")
