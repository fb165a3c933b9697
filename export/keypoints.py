"""The keypoint architecture's trunk (issue 11): CoordConv + spatial soft-argmax on the bottleneck.

The RTP end pose depends on where the nipple is in the image; the paper's trunk pools the 32x32
bottleneck down to 4x4 and loses that position. :class:`KeypointTrunk` keeps full resolution,
appends constant coordinate channels (CoordConv, inside the graph: the shared image preprocessing
is unchanged) and reads K image keypoints as the expected coordinates of K softmax heatmaps
(:class:`deepmp_edge.export.models.CNNHead` with ``keypoints`` > 0 concatenates their features to
the trunk's before the dense layer).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["KeypointTrunk"]


class KeypointTrunk(nn.Module):
    """Bottleneck (B, 3, 32, 32) -> K soft-argmax keypoints (B, K, 2) in [-1, 1] and their features.

    CoordConv: two constant channels (x, y in [-1, 1]) are appended to the bottleneck, then three
    3x3 convs of ``width`` channels at full 32x32 resolution, dilated 1, 2 and 4 (a 15-cell
    receptive field, about the phantom's size; BatchNorm, ReLU), a 1x1 conv to K heatmaps and a
    spatial softmax with a learned temperature; the keypoints are the heatmaps' expected
    coordinates (sub-cell precision). Features (B, 6 K): x, y, sin/cos(pi x), sin/cos(pi y).
    """

    def __init__(self, n_keypoints: int = 2, width: int = 16, size: int = 32) -> None:
        super().__init__()
        lin = torch.linspace(-1.0, 1.0, size)
        yy, xx = torch.meshgrid(lin, lin, indexing="ij")
        self.register_buffer("coords", torch.stack([xx, yy])[None])  # [1, 2, S, S]
        layers: list[nn.Module] = []
        cin = 5
        for dil in (1, 2, 4):
            layers += [nn.Conv2d(cin, width, 3, padding=dil, dilation=dil), nn.BatchNorm2d(width), nn.ReLU()]
            cin = width
        self.net = nn.Sequential(*layers)
        self.heat = nn.Conv2d(width, n_keypoints, 1)
        self.log_temp = nn.Parameter(torch.zeros(()))
        self.n_keypoints = n_keypoints
        self.n_features = 6 * n_keypoints

    @staticmethod
    def pixel_to_grid(uv256: np.ndarray, size: int = 32) -> np.ndarray:
        """Pixels (..., 2) of the 256x256 image -> the keypoints' [-1, 1] grid (bottleneck cell centres
        at -1 + 2 i / (size - 1); cell i covers pixels 8 i .. 8 i + 7, centre 8 i + 3.5)."""
        cell = 256 // size
        return -1.0 + 2.0 * (np.asarray(uv256, dtype=np.float64) - (cell - 1) / 2) / (cell * (size - 1))

    def keypoints(self, z: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, K, 2) expected (x, y) of each heatmap, in [-1, 1]."""
        b = z.shape[0]
        x = torch.cat([z, self.coords.expand(b, -1, -1, -1)], dim=1)
        h = self.heat(self.net(x)) * torch.exp(self.log_temp)  # [B, K, S, S]
        p = torch.softmax(h.flatten(2), dim=2)  # [B, K, S*S]
        grid = self.coords.flatten(2)  # [1, 2, S*S]
        return torch.matmul(p, grid.transpose(1, 2))  # [B, K, 2]

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (features (B, 6 K), keypoints (B, K, 2))."""
        kp = self.keypoints(z)
        a = torch.pi * kp
        f = torch.cat([kp, torch.sin(a), torch.cos(a)], dim=2).flatten(1)
        return f, kp
