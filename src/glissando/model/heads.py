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

Rotation (``GlissandoConfig.rotation_repr``, ``rotation_frame``; docs/model.md):

- ``"quaternion"`` (the paper): 4 raw values, normalised (`normalize_quaternion`);
  ``"6d"`` (Zhou et al., CVPR 2019): 6 raw values read as two 3-vectors (the first two columns of
  the matrix, row-major ``(3, 2)``), orthonormalised by Gram-Schmidt (`rotation_from_6d`):
  continuous, with no antipodal or normalisation singularity.
- ``"axis_twist"``: the symmetry axis and the spin about it, predicted apart (swing-twist):
  3 raw values for the rotated canonical +y axis ``a`` (normalised) and, for ``K =
  twist_bins`` bins of the spin ``phi`` about that axis, ``K`` logits and ``K`` offsets (in
  bins). ``R = A(a) R_up R_y(phi)`` with ``R_up = diag(1, -1, -1)`` (the upright pose: canonical
  +y along the camera's up, -y) and ``A(a)`` the smallest rotation taking -y onto ``a``;
  ``phi = (k + 0.5 + offset_k) 2 pi / K`` for the most likely bin ``k``. The spin is a
  classification: a multimodal guess picks a mode instead of averaging the modes into a wrong
  rotation, and the symmetric objects' loss simply leaves the spin out
  (`glissando.losses`).
  With ``axis_bins = M > 0`` the axis is a classification too: ``M`` logits over fixed
  directions spread evenly on the sphere (`axis_bin_directions`) and, per direction, a 3-vector
  residual; the axis is ``normalize(d_k + r_k)`` for the most likely ``k``: a coarse class,
  then a local correction, as for the spin, so that a rare axis (a lying bottle among upright
  ones) is a class of its own rather than a pull on one shared regression.
- ``"camera"`` (egocentric, the paper): the head's rotation is canonical -> camera.
  ``"allocentric"``: the head's rotation is relative to the viewing ray through the crop
  centre: ``R_camera = R_ray R_head`` with ``R_ray`` the smallest rotation taking the camera's
  +z axis onto that ray (`viewing_ray_quaternion`). An object that moves across the image along
  with its ray keeps its appearance in the crop and its allocentric rotation, whereas its
  camera-frame rotation changes by up to ``atan(offset / f)`` (~19 deg for 200 px at
  f = 591 px), which a crop cannot show.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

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


#: Output bias of the rotation head per ``GlissandoConfig.rotation_repr``: the identity rotation.
ROTATION_BIAS = {
    "quaternion": (0.0, 0.0, 0.0, 1.0),
    "6d": (1.0, 0.0, 0.0, 1.0, 0.0, 0.0),
}


def rotation_bias(rotation_repr: str, twist_bins: int, axis_bins: int = 0) -> tuple[float, ...]:
    """The rotation head's output bias: the identity rotation, or for ``"axis_twist"`` the
    upright axis (-y) with uniform spin-bin logits and zero offsets. With ``axis_bins`` the
    direction nearest -y has logit 1 (the others 0) and the residual that makes it exactly -y
    (the others 0), so the untrained head predicts upright objects as without bins."""
    if rotation_repr == "axis_twist":
        axis: tuple[float, ...] = (0.0, -1.0, 0.0)
        if axis_bins:
            # Plain numbers, computed on the CPU even where the network is being built on the
            # meta device (the weights loader checks shapes there first).
            up = torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64, device="cpu")
            k = int(nearest_axis_bin(up, axis_bins)[0])
            logits = torch.zeros(axis_bins, dtype=torch.float64, device="cpu")
            logits[k] = 1.0
            residuals = torch.zeros(axis_bins, 3, dtype=torch.float64, device="cpu")
            directions = axis_bin_directions(axis_bins, "cpu", torch.float64)
            residuals[k] = up[0] - directions[k]
            axis = tuple(logits.tolist()) + tuple(residuals.flatten().tolist())
        return axis + (0.0,) * (2 * twist_bins)
    return ROTATION_BIAS[rotation_repr]


def axis_bin_directions(
    bins: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """``(bins, 3)`` unit vectors spread evenly over the sphere: a Fibonacci lattice about the
    camera's y axis (``y_i = 1 - (2 i + 1) / bins``, azimuth ``i`` times the golden angle).
    Deterministic, so it is computed where needed instead of stored. No direction is exactly
    ``+y`` (upside down), where the axis's rotation `_smallest_rotation_from_up` is singular."""
    i = torch.arange(bins, device=device, dtype=torch.float64)
    height = 1.0 - (2.0 * i + 1.0) / bins
    radius = torch.sqrt((1.0 - height * height).clamp_min(0.0))
    azimuth = i * (math.pi * (3.0 - math.sqrt(5.0)))
    directions = torch.stack([radius * torch.cos(azimuth), height, radius * torch.sin(azimuth)], 1)
    return directions.to(dtype)


def nearest_axis_bin(axis: torch.Tensor, bins: int) -> torch.Tensor:
    """Index ``(B,)`` int64 of the `axis_bin_directions` nearest to each unit ``axis (B, 3)``."""
    directions = axis_bin_directions(bins, axis.device, axis.dtype)
    return (axis @ directions.T).argmax(dim=-1)


def axis_bins_near(axis: torch.Tensor, bins: int) -> torch.Tensor:
    """``(B, bins)`` bool: the `axis_bin_directions` within one lattice spacing
    (``sqrt(4 pi / bins)`` radians, the side of a direction's share of the sphere) of each unit
    ``axis (B, 3)``, and always the nearest one."""
    directions = axis_bin_directions(bins, axis.device, axis.dtype)
    cosine = axis @ directions.T
    near = cosine >= math.cos(min(math.sqrt(4.0 * math.pi / bins), math.pi))
    nearest = torch.nn.functional.one_hot(cosine.argmax(dim=-1), bins).to(torch.bool)
    return near | nearest


def refined_axes(directions: torch.Tensor, residuals: torch.Tensor) -> torch.Tensor:
    """``normalize(d_k + r_k)`` for every direction: ``directions (M, 3)``, ``residuals (B, M,
    3)`` -> ``(B, M, 3)`` unit vectors (the decoder picks the most likely one, the loss trains
    those near the true axis)."""
    axes = directions[None] + residuals
    return axes / torch.linalg.vector_norm(axes, dim=-1, keepdim=True).clamp_min(1e-8)


def _init_output(layer: nn.Linear, bias: Sequence[float], zero: bool = False) -> None:
    # Small weights: the first predictions are the bias (a sane pose), and the gradients still
    # reach the hidden layers. ``zero``: a residual head that must start at exactly its prior.
    if zero:
        nn.init.zeros_(layer.weight)
    else:
        nn.init.normal_(layer.weight, 0.0, 1e-3)
    with torch.no_grad():
        layer.bias.copy_(torch.tensor(bias, dtype=layer.bias.dtype))


def normalize_quaternion(q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Raw ``(..., 4)`` xyzw -> unit quaternion with ``w >= 0`` (the norm is clamped at ``eps`` so
    the division never makes NaN; an exactly zero output stays zero)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(eps)
    return torch.where(q[..., 3:4] < 0, -q, q)


def rotation_from_6d(raw: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> rotation ``(..., 3, 3)``: the values are the first two columns of the
    matrix (row-major ``(3, 2)``), orthonormalised by Gram-Schmidt (roma.special_gramschmidt)."""
    import roma

    return roma.special_gramschmidt(raw.reshape(*raw.shape[:-1], 3, 2))


#: ``R_up``: the rotation of an upright object (canonical +y onto the camera's up, -y).
UPRIGHT = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


def _smallest_rotation_from_up(axis: torch.Tensor) -> torch.Tensor:
    """``(B, 3)`` unit vectors -> ``(B, 3, 3)``: the smallest rotation taking -y onto each (the
    half-angle quaternion ``normalize((u x a, 1 + u . a))`` with ``u = -y``; defined except for
    ``a = +y``, an upside-down object, where the norm is clamped)."""
    from glissando.geometry import quaternion_to_matrix

    x, y, z = axis.unbind(-1)
    # u x a with u = (0, -1, 0): (-z, 0, x); u . a = -y.
    q = torch.stack([-z, torch.zeros_like(y), x, 1.0 - y], dim=-1)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-8)
    return quaternion_to_matrix(q)


def rotation_from_axis_twist(axis: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """The rotation with canonical +y onto ``axis (B, 3)`` (unit) and spin ``phi (B,)`` (radians)
    about it: ``A(axis) R_up R_y(phi)`` (module docstring)."""
    c, s = torch.cos(phi), torch.sin(phi)
    zero, one = torch.zeros_like(phi), torch.ones_like(phi)
    spin = torch.stack(
        [
            torch.stack([c, zero, s], -1),
            torch.stack([zero, one, zero], -1),
            torch.stack([-s, zero, c], -1),
        ],
        dim=-2,
    )
    upright = spin.new_tensor(UPRIGHT)
    return _smallest_rotation_from_up(axis) @ upright @ spin


def axis_twist_from_rotation(rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of `rotation_from_axis_twist`: ``(B, 3, 3)`` -> ``axis (B, 3)``, ``phi (B,)`` in
    ``[0, 2 pi)``."""
    axis = rotation[..., :, 1]
    upright = rotation.new_tensor(UPRIGHT)
    spin = upright.transpose(-1, -2) @ _smallest_rotation_from_up(axis).transpose(-1, -2) @ rotation
    phi = torch.atan2(spin[..., 0, 2], spin[..., 0, 0])
    return axis, torch.remainder(phi, 2 * math.pi)


def twist_bin_targets(phi: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Spin ``phi (B,)`` radians -> its bin ``(B,)`` int64 in ``0..bins-1`` and the offset from
    the bin's centre ``(B,)`` in bins, in ``[-0.5, 0.5)``."""
    position = torch.remainder(phi, 2 * math.pi) * (bins / (2 * math.pi))
    index = torch.floor(position).long().clamp_(0, bins - 1)
    return index, position - index - 0.5


class AxisTwist(NamedTuple):
    """`decode_axis_twist`'s result: ``rotation (B, 3, 3)``; the spin classifier's ``logits``
    and ``offsets (B, bins)``; with ``axis_bins = M > 0`` the axis classifier's ``axis_logits (B,
    M)`` and ``axis_residuals (B, M, 3)``, else None."""

    rotation: torch.Tensor
    logits: torch.Tensor
    offsets: torch.Tensor
    axis_logits: torch.Tensor | None = None
    axis_residuals: torch.Tensor | None = None


def decode_axis_twist(raw: torch.Tensor, bins: int, axis_bins: int = 0) -> AxisTwist:
    """Raw ``(B, 3 + 2 bins)`` head output (``(B, 4 M + 2 bins)`` with ``axis_bins = M``) ->
    `AxisTwist`: the axis is the regressed vector (or the most likely direction plus its
    residual), the spin the most likely bin's centre plus its offset."""
    axis_logits = axis_residuals = None
    if axis_bins:
        axis_logits = raw[:, :axis_bins]
        axis_residuals = raw[:, axis_bins : 4 * axis_bins].reshape(-1, axis_bins, 3)
        directions = axis_bin_directions(axis_bins, raw.device, raw.dtype)
        pick = axis_logits.argmax(dim=-1).view(-1, 1, 1).expand(-1, 1, 3)
        axis = refined_axes(directions, axis_residuals).gather(1, pick).squeeze(1)
        start = 4 * axis_bins
    else:
        axis = raw[:, :3]
        axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-8)
        start = 3
    logits, offsets = raw[:, start : start + bins], raw[:, start + bins : start + 2 * bins]
    index = logits.argmax(dim=-1, keepdim=True)
    offset = offsets.gather(-1, index).squeeze(-1)
    phi = (index.squeeze(-1).to(raw.dtype) + 0.5 + offset) * (2 * math.pi / bins)
    return AxisTwist(
        rotation_from_axis_twist(axis, phi), logits, offsets, axis_logits, axis_residuals
    )


def quaternion_product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a b`` of ``(..., 4)`` xyzw quaternions: the rotation ``R(a) R(b)``."""
    import roma

    return roma.quat_product(a, b)


def viewing_ray_quaternion(K_crop: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """``K_crop (B, 3, 3)``, ``image_size (H, W)`` -> unit quaternion ``(B, 4)`` xyzw of the
    smallest rotation taking the camera's +z axis onto the ray through the crop centre.

    For unit vectors ``a = e_z`` and ``b`` (the ray), the half-angle quaternion is
    ``normalize((a x b, 1 + a . b))``; ``1 + a . b > 0`` for every ray in front of the camera, so
    no trigonometry and no branch (exportable).
    """
    h, w = image_size
    # K^-1 (u, v, 1) of the upper-triangular K, written out (ONNX has no linalg.solve).
    fx, fy = K_crop[..., 0, 0], K_crop[..., 1, 1]
    skew, cx, cy = K_crop[..., 0, 1], K_crop[..., 0, 2], K_crop[..., 1, 2]
    y_n = ((h - 1) / 2.0 - cy) / fy
    x_n = ((w - 1) / 2.0 - cx - skew * y_n) / fx
    ray = torch.stack([x_n, y_n, torch.ones_like(x_n)], dim=-1)
    ray = ray / torch.linalg.vector_norm(ray, dim=-1, keepdim=True)
    x, y, z = ray.unbind(-1)
    # e_z x ray = (-y, x, 0); e_z . ray = z.
    q = torch.stack([-y, x, torch.zeros_like(z), 1.0 + z], dim=-1)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def camera_to_allocentric(
    rotation: torch.Tensor, K_crop: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """Canonical -> camera ``rotation (B, 3, 3)`` -> the allocentric rotation ``R_ray^T R`` of a
    crop (the exact inverse of the network's conversion; for analysis and tests)."""
    from glissando.geometry import quaternion_to_matrix

    R_ray = quaternion_to_matrix(viewing_ray_quaternion(K_crop, image_size))
    return R_ray.transpose(-1, -2) @ rotation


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
        rotation_repr: str = "quaternion",
        residual_translation: bool = False,
        twist_bins: int = 12,
        axis_bins: int = 0,
    ):
        super().__init__()
        self.joint = joint
        # Identity rotation: xyzw quaternion, or the first two columns of I (row-major (3, 2)).
        self._rotation_bias = rotation_bias(rotation_repr, twist_bins, axis_bins)
        self.rotation_width = len(self._rotation_bias)
        # A residual from the category's mean translation parameters starts at exactly zero
        # (weights and bias), so the untrained head predicts the category mean.
        self.residual_translation = residual_translation
        self._translation_bias = (
            (0.0, 0.0, 0.0) if residual_translation else (0.0, 0.0, math.log(init_depth_ratio))
        )
        if joint:
            self.pose = mlp(in_features, hidden, self.rotation_width + 3, norm_layer)
        else:
            self.rotation = mlp(in_features, hidden, self.rotation_width, norm_layer)
            self.translation = mlp(in_features, hidden, 3, norm_layer)

    def reset_output_layers(self) -> None:
        if self.joint:
            _init_output(self.pose[-1], self._rotation_bias + self._translation_bias)
            if self.residual_translation:
                nn.init.zeros_(self.pose[-1].weight[self.rotation_width :])
        else:
            _init_output(self.rotation[-1], self._rotation_bias)
            _init_output(
                self.translation[-1], self._translation_bias, zero=self.residual_translation
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x (B, in_features)`` -> raw rotation ``(B, 4 | 6 | 3 + 2 bins | 4 M + 2 bins)``
        and translation parameters ``(B, 3)`` (residuals from the category mean with
        ``residual_translation``)."""
        if self.joint:
            out = self.pose(x)
            return out[:, : self.rotation_width], out[:, self.rotation_width :]
        return self.rotation(x), self.translation(x)


class NOCSHead(nn.Module):
    """Dense canonical coordinates (`GlissandoConfig.nocs_head`): a feature map ``(B, C, H,
    W)`` -> ``(B, 3, H, W)``, each pixel's centred canonical point (NOCS frame, ~[-0.5, 0.5]).

    A 3x3 convolution (``hidden`` channels, norm, ReLU) then a 1x1 one to the three
    coordinates; the output layer starts at zero, the object's centre, so the untrained map is
    the constant guess of least squared error for a centred object.
    """

    def __init__(self, in_channels: int, hidden: int, norm_layer: NormLayer):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False),
            norm_layer(hidden),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(hidden, 3, 1)

    def reset_output_layers(self) -> None:
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.features(x))


class ScaleHead(nn.Module):
    """``(B, in_features)`` -> ``log s`` ``(B,)`` (s = metric bbox diagonal, metres), or its
    residual from the category's mean log scale (``residual``)."""

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        init_scale: float,
        norm_layer: NormLayer,
        residual: bool = False,
    ):
        super().__init__()
        # residual: the output is added to the category's mean log scale and starts at 0.
        self.residual = residual
        self._bias = (0.0,) if residual else (math.log(init_scale),)
        self.mlp = mlp(in_features, hidden, 1, norm_layer)

    def reset_output_layers(self) -> None:
        _init_output(self.mlp[-1], self._bias, zero=self.residual)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x).squeeze(-1)
