"""PointNet++ VAE encoder of Glissando-Net (paper section 3.2), used in training only.

Five set-abstraction (SA) levels. Level i takes the ``n_{i-1}`` points of level i-1 (level 0 = the
input cloud) with their features, keeps ``n_i`` farthest-point-sampled centres, gathers the
``k_i`` ball-query neighbours of each centre, runs a shared MLP (1x1 conv, GroupNorm, ReLU) on
``[(x_neighbour - x_centre) / radius_i, feature_neighbour]`` and max-pools over the neighbours.
Offsets are divided by the ball radius so that every level sees inputs of the same range.

The feature transform module hooks in after each level (``extra_features``): the RoI features that
the image decoder has at the centres' projections are concatenated with the level's SA features
and the result is the next level's input feature. After level 5 a max-pool over its centres gives a
global vector; two FC layers give ``mu`` and ``logvar`` (``(B, latent_dim)`` each).

The point hierarchy (FPS and ball-query indices) comes from `glissando.ops.build_point_hierarchy`
(``{"fps": [(B, n_i)], "group": [(B, n_i, k_i)]}``, each indexing the level below).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from glissando.model.unet import NormLayer


def gather_points(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values (B, N, C)``, ``index (B, *S)`` int64 in ``[0, N)`` -> ``(B, *S, C)``."""
    b, _, c = values.shape
    flat = index.reshape(b, -1)
    out = torch.gather(values, 1, flat.unsqueeze(-1).expand(-1, -1, c))
    return out.reshape(*index.shape, c)


class SetAbstraction(nn.Module):
    """One SA level: grouped shared MLP and max-pool. Channels: ``in_features`` -> ``mlp[-1]``."""

    def __init__(self, in_features: int, mlp: Sequence[int], radius: float, norm_layer: NormLayer):
        super().__init__()
        self.radius = float(radius)
        layers: list[nn.Module] = []
        width = 3 + in_features
        for out in mlp:
            layers += [nn.Conv2d(width, out, 1, bias=False), norm_layer(out), nn.ReLU(inplace=True)]
            width = out
        self.mlp = nn.Sequential(*layers)
        self.out_features = width

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None,
        fps_index: torch.Tensor,
        group_index: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``xyz (B, N, 3)``, ``features (B, N, C)`` or None, ``fps_index (B, n)``,
        ``group_index (B, n, k)`` -> ``centres (B, n, 3)``, ``features (B, n, mlp[-1])``."""
        centres = gather_points(xyz, fps_index)
        offsets = (gather_points(xyz, group_index) - centres.unsqueeze(2)) / self.radius
        grouped = offsets
        if features is not None:
            grouped = torch.cat([offsets, gather_points(features, group_index)], dim=-1)
        # (B, n, k, C) -> (B, C, n, k) for the 1x1 convs, then max over the k neighbours. `max`
        # (with indices) rather than `amax`: its backward is a scatter, ~5x cheaper than amax's
        # tie-splitting mask on CPU (measured); the values are identical.
        out = self.mlp(grouped.permute(0, 3, 1, 2)).max(dim=3).values
        return centres, out.transpose(1, 2)


ExtraFeatures = Callable[[int, torch.Tensor], torch.Tensor | None]


class PointCloudEncoder(nn.Module):
    """PointNet++ VAE encoder: canonical cloud + hierarchy (+ per-level extra features) ->
    ``(mu, logvar)`` each ``(B, latent_dim)``.

    ``extra_channels[i]`` is the width of the features appended after SA level i (0 = none).
    """

    def __init__(
        self,
        latent_dim: int,
        mlps: Sequence[Sequence[int]],
        radii: Sequence[float],
        extra_channels: Sequence[int],
        norm_layer: NormLayer,
    ):
        super().__init__()
        if not (len(mlps) == len(radii) == len(extra_channels)):
            raise ValueError("PointCloudEncoder: mlps, radii and extra_channels differ in length")
        self.extra_channels = tuple(int(c) for c in extra_channels)
        self.levels = nn.ModuleList()
        in_features = 0
        for mlp, radius, extra in zip(mlps, radii, self.extra_channels):
            level = SetAbstraction(in_features, mlp, radius, norm_layer)
            self.levels.append(level)
            in_features = level.out_features + extra
        self.fc_mu = nn.Linear(in_features, latent_dim)
        self.fc_logvar = nn.Linear(in_features, latent_dim)

    def reset_output_layers(self) -> None:
        """Small output weights: mu ~ 0 and logvar ~ 0 (sigma ~ 1) at the start."""
        for fc in (self.fc_mu, self.fc_logvar):
            nn.init.normal_(fc.weight, 0.0, 1e-3)
            nn.init.zeros_(fc.bias)

    def forward(
        self,
        points: torch.Tensor,
        hierarchy: dict,
        extra_features: ExtraFeatures | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``points (B, N, 3)`` canonical; ``hierarchy`` as from ``build_point_hierarchy``;
        ``extra_features(level, centres (B, n_i, 3)) -> (B, n_i, extra_channels[level])`` or
        None. Returns ``mu, logvar`` ``(B, latent_dim)``."""
        xyz, features = points, None
        for i, level in enumerate(self.levels):
            xyz, features = level(xyz, features, hierarchy["fps"][i], hierarchy["group"][i])
            if self.extra_channels[i]:
                if extra_features is None:
                    raise ValueError(
                        f"PointCloudEncoder: level {i} expects {self.extra_channels[i]} extra "
                        f"feature channels but no extra_features callable was given"
                    )
                extra = extra_features(i, xyz)
                features = torch.cat([features, extra.to(features.dtype)], dim=-1)
        global_feature = features.max(dim=1).values
        return self.fc_mu(global_feature), self.fc_logvar(global_feature)
