"""Point decoder of Glissando-Net (paper section 3.2/3.5): z -> canonical point cloud.

Five FC layers (paper: 256, 512, 1024, 2048, 4096 nodes), each FC -> GroupNorm -> ReLU. Layer 1
takes ``z``; layers 2..5 take the previous output concatenated with one decoder-side transform
vector (``extra_dims[j]``; 0 when DisDe). One FC maps the 4096-d output to ``N x 3`` points.

Output layer choice: **linear** (no tanh): canonical points lie in [-0.5, 0.5]^3 but a tanh would
saturate and flatten gradients at the box faces, where many points of boxy shapes (laptops,
cameras) lie. Its weights start small (std ``0.01 / sqrt(fan_in)``) and its bias is a random
cloud uniform in [-0.25, 0.25]^3, so the first prediction is a spread-out blob (distinct points
for EMD/Chamfer) that depends weakly on the input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from glissando.model.unet import NormLayer, linear_norm_relu


class PointDecoder(nn.Module):
    """``z (B, latent)``, vectors for layers 2..5 -> ``points (B, N, 3)``, ``hidden (B, W)``."""

    def __init__(
        self,
        latent_dim: int,
        widths: Sequence[int],
        extra_dims: Sequence[int],
        num_points: int,
        norm_layer: NormLayer,
    ):
        super().__init__()
        if len(extra_dims) != len(widths) - 1:
            raise ValueError("PointDecoder: need one extra_dims entry per FC layer after the first")
        self.num_points = int(num_points)
        self.extra_dims = (0, *(int(d) for d in extra_dims))
        self.layers = nn.ModuleList()
        width = latent_dim
        for out, extra in zip(widths, self.extra_dims):
            self.layers.append(linear_norm_relu(width + extra, out, norm_layer))
            width = out
        self.out_features = width
        self.to_points = nn.Linear(width, 3 * self.num_points)

    def reset_output_layer(self) -> None:
        fc = self.to_points
        nn.init.normal_(fc.weight, 0.0, 0.01 / math.sqrt(fc.in_features))
        with torch.no_grad():
            fc.bias.uniform_(-0.25, 0.25)

    def forward(
        self, z: torch.Tensor, extras: Sequence[torch.Tensor | None]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``extras[j]`` is the vector joining the input of layer ``j + 1`` (None when DisDe)."""
        x = z
        for j, layer in enumerate(self.layers):
            if j > 0 and self.extra_dims[j]:
                x = torch.cat([x, extras[j - 1]], dim=1)
            x = layer(x)
        points = self.to_points(x).view(x.shape[0], self.num_points, 3)
        return points, x
