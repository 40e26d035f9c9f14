"""Pose and scale heads of Glissando-Net and the crop-invariant translation parameterisation.

Heads (paper section 3.5): two MLPs of five FC layers (4 hidden FC -> GN -> ReLU, then a linear
output) on the pose features: one outputs a quaternion (4), the other the translation parameters
(3). ``pose_head="joint"`` (the paper's single-network ablation) uses one such MLP outputting 7
values. The scale head (not in the paper; needed for metric pose) is a smaller MLP outputting
``log s`` (metres).

Quaternion convention: ``xyzw`` (roma's order), unit norm, sign chosen with ``w >= 0``
(``q`` and ``-q`` are the same rotation; fixing the hemisphere makes outputs comparable).

Translation parameterisation (a crop hides the absolute position, so the head predicts quantities
that do not change when the same object is cropped elsewhere or zoomed): the head outputs
``(du, dv, l)`` and, for a crop of ``W x H`` pixels with intrinsics ``K_crop`` (focal ``fx, fy``
in crop pixels),

- object centre pixel ``u = (W - 1) / 2 + du * W``, ``v = (H - 1) / 2 + dv * H``
  (crop centre plus an offset in crop sizes; pixel centres at integers);
- depth ``z = exp(l) * f / S`` with ``f / S = (fx / W + fy / H) / 2``: ``z * S / f`` is the metric
  width of the crop at the object's depth, invariant to where the crop is and how it is resized;
- ``t = z * K_crop^{-1} (u, v, 1)``: back-projection to metres in the camera frame.

`encode_translation` is the exact inverse (used for tests and as a regression target).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from glissando.model.unet import NormLayer, linear_norm_relu


def mlp(
    in_features: int, hidden: Sequence[int], out_features: int, norm_layer: NormLayer
) -> nn.Sequential:
    """Hidden FC -> norm -> ReLU layers, then a linear output layer (``len(hidden) + 1`` FCs)."""
    layers: list[nn.Module] = []
    width = in_features
    for h in hidden:
        layers.append(linear_norm_relu(width, h, norm_layer))
        width = h
    layers.append(nn.Linear(width, out_features))
    return nn.Sequential(*layers)


def _init_output(layer: nn.Linear, bias: Sequence[float]) -> None:
    # Small weights: the first predictions are the bias (a sane pose), and the gradients still
    # reach the hidden layers.
    nn.init.normal_(layer.weight, 0.0, 1e-3)
    with torch.no_grad():
        layer.bias.copy_(torch.tensor(bias, dtype=layer.bias.dtype))


def normalize_quaternion(q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Raw ``(..., 4)`` xyzw -> unit quaternion with ``w >= 0`` (the norm is clamped at ``eps`` so
    the division never makes NaN; an exactly zero output stays zero)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(eps)
    return torch.where(q[..., 3:4] < 0, -q, q)


def _crop_focal_ratio(K_crop: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    h, w = image_size
    return 0.5 * (K_crop[..., 0, 0] / w + K_crop[..., 1, 1] / h)


def decode_translation(
    params: torch.Tensor, K_crop: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """``params (B, 3)`` = ``(du, dv, log z S/f)``, ``K_crop (B, 3, 3)``, ``image_size (H, W)``
    -> translation ``(B, 3)`` metres (camera frame). See the module docstring."""
    h, w = image_size
    du, dv, log_ratio = params.unbind(-1)
    u = (w - 1) / 2.0 + du * w
    v = (h - 1) / 2.0 + dv * h
    z = torch.exp(log_ratio) * _crop_focal_ratio(K_crop, image_size)
    fx, fy = K_crop[..., 0, 0], K_crop[..., 1, 1]
    skew, cx, cy = K_crop[..., 0, 1], K_crop[..., 0, 2], K_crop[..., 1, 2]
    y_n = (v - cy) / fy
    x_n = (u - cx - skew * y_n) / fx
    return torch.stack([x_n * z, y_n * z, z], dim=-1)


def encode_translation(
    translation: torch.Tensor, K_crop: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """Inverse of `decode_translation`: ``t (B, 3)`` metres (``z > 0``) -> ``(du, dv, l)``."""
    h, w = image_size
    p = (K_crop @ translation.unsqueeze(-1)).squeeze(-1)
    z = translation[..., 2]
    u, v = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    du = (u - (w - 1) / 2.0) / w
    dv = (v - (h - 1) / 2.0) / h
    log_ratio = torch.log(z / _crop_focal_ratio(K_crop, image_size))
    return torch.stack([du, dv, log_ratio], dim=-1)


class PoseHeads(nn.Module):
    """Rotation and translation regression from pose features ``(B, in_features)``.

    ``joint=False``: two MLPs (quaternion, translation); ``joint=True``: one MLP for both.
    Returns the raw quaternion ``(B, 4)`` and translation parameters ``(B, 3)``.
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        joint: bool,
        init_depth_ratio: float,
        norm_layer: NormLayer,
    ):
        super().__init__()
        self.joint = joint
        self._quaternion_bias = (0.0, 0.0, 0.0, 1.0)  # identity rotation, xyzw
        self._translation_bias = (0.0, 0.0, math.log(init_depth_ratio))  # crop centre
        if joint:
            self.pose = mlp(in_features, hidden, 7, norm_layer)
        else:
            self.rotation = mlp(in_features, hidden, 4, norm_layer)
            self.translation = mlp(in_features, hidden, 3, norm_layer)

    def reset_output_layers(self) -> None:
        if self.joint:
            _init_output(self.pose[-1], self._quaternion_bias + self._translation_bias)
        else:
            _init_output(self.rotation[-1], self._quaternion_bias)
            _init_output(self.translation[-1], self._translation_bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.joint:
            out = self.pose(x)
            return out[:, :4], out[:, 4:]
        return self.rotation(x), self.translation(x)


class ScaleHead(nn.Module):
    """``(B, in_features)`` -> ``log s`` ``(B,)`` (s = metric bbox diagonal, metres)."""

    def __init__(
        self, in_features: int, hidden: Sequence[int], init_scale: float, norm_layer: NormLayer
    ):
        super().__init__()
        self._bias = (math.log(init_scale),)
        self.mlp = mlp(in_features, hidden, 1, norm_layer)

    def reset_output_layers(self) -> None:
        _init_output(self.mlp[-1], self._bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x).squeeze(-1)
