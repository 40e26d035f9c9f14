"""RoIAlign at points: sample a feature map at projected 3D points (feature transform module).

``roi_align_points`` equals RoIAlign (Mask R-CNN / torchvision ``roi_align``) with
``aligned=True`` and output size 1x1, applied to an axis-aligned square box of side ``box_size``
(input-image pixels) centred on each point; ``box_size=0`` is plain bilinear sampling at the point.
torchvision is not used (it does not load beside the CPU torch build here): the fast version is
``torch.nn.functional.grid_sample`` with border padding plus an inside mask, checked against the
line-by-line ``roi_align_points_naive``.

Coordinate conventions (read this before passing coordinates):

- ``uv`` are **input-image pixel coordinates with the centre of the top-left pixel at (0, 0)**
  (the project's convention, docs/internals.md): pixel (u, v) covers [u - 0.5, u + 0.5).
- RoIAlign's box coordinates use pixel *edges* at integers (pixel j covers [j, j + 1)), so the
  box around a point is ``[u + 0.5 - box_size/2, u + 0.5 + box_size/2]`` in those coordinates.
- ``aligned=True`` scales box coordinates by ``spatial_scale`` and subtracts 0.5, giving
  *feature-index* coordinates (feature pixel j has its centre at j). With
  ``spatial_scale = feature_W / image_W`` (the same factor for H), a point at image pixel centre
  u therefore lands at feature coordinate ``(u + 0.5) * spatial_scale - 0.5``: the centres of
  the image pixels covered by feature pixel j average to feature coordinate j.
- Samples: ``sampling_ratio`` x ``sampling_ratio`` points at the centres of a regular grid over
  the box (all at the point when ``box_size=0``), averaged.
- Border rules (RoIAlign's ``bilinear_interpolate``): a sample with feature coordinate
  y < -1 or y > H or x < -1 or x > W contributes 0 (but still counts in the average);
  otherwise a coordinate <= 0 is clamped to 0 and one >= size - 1 is clamped to size - 1.
- Gradients flow to ``features`` always, and to ``uv`` through the bilinear weights (zero where a
  coordinate is clamped or the sample is outside, as in RoIAlign).
"""

from __future__ import annotations

import math
import numbers

import torch
import torch.nn.functional as F

from glissando.ops._checks import check_finite, check_positive_float, check_positive_int

__all__ = ["roi_align_points", "roi_align_points_naive"]


def _check(
    features: torch.Tensor,
    uv: torch.Tensor,
    spatial_scale: float,
    box_size: float,
    sampling_ratio: int,
) -> tuple[float, float, int]:
    if not isinstance(features, torch.Tensor) or features.ndim != 4:
        shape = tuple(features.shape) if isinstance(features, torch.Tensor) else type(features)
        raise ValueError(f"features must have shape (B, C, H, W), got {shape}")
    if not features.is_floating_point():
        raise ValueError(f"features must be a floating-point tensor, got {features.dtype}")
    if not isinstance(uv, torch.Tensor) or uv.ndim != 3 or uv.shape[-1] != 2:
        shape = tuple(uv.shape) if isinstance(uv, torch.Tensor) else type(uv)
        raise ValueError(f"uv must have shape (B, P, 2) as (u, v) pixels, got {shape}")
    if uv.shape[0] != features.shape[0]:
        raise ValueError(
            f"features and uv must have the same batch size, got {features.shape[0]} and "
            f"{uv.shape[0]}"
        )
    if uv.device != features.device:
        raise ValueError(f"features is on {features.device} but uv is on {uv.device}")
    check_finite("uv", uv)
    spatial_scale = check_positive_float("spatial_scale", spatial_scale)
    if (
        isinstance(box_size, bool)
        or not isinstance(box_size, numbers.Real)
        or not math.isfinite(float(box_size))
        or float(box_size) < 0
    ):
        raise ValueError(f"box_size must be a finite number >= 0 (input pixels), got {box_size!r}")
    sampling_ratio = check_positive_int("sampling_ratio", sampling_ratio)
    return spatial_scale, float(box_size), sampling_ratio


def _sample_coordinates(
    uv: torch.Tensor, spatial_scale: float, box_size: float, sampling_ratio: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature-index coordinates of every sample: uv (B, P, 2) -> x, y each (B, P, S*S)."""
    s = sampling_ratio
    # Sample offsets inside the box, in box units: (i + 0.5) / s for i in 0..s-1.
    frac = (torch.arange(s, dtype=uv.dtype, device=uv.device) + 0.5) / s
    frac_y, frac_x = torch.meshgrid(frac, frac, indexing="ij")
    frac_x, frac_y = frac_x.reshape(-1), frac_y.reshape(-1)  # (S*S,), iy-major like RoIAlign
    box = box_size * spatial_scale
    start_x = (uv[..., 0:1] + 0.5 - box_size / 2) * spatial_scale - 0.5  # (B, P, 1)
    start_y = (uv[..., 1:2] + 0.5 - box_size / 2) * spatial_scale - 0.5
    return start_x + frac_x * box, start_y + frac_y * box


def roi_align_points(
    features: torch.Tensor,
    uv: torch.Tensor,
    spatial_scale: float,
    box_size: float = 0.0,
    sampling_ratio: int = 1,
) -> torch.Tensor:
    """RoIAlign (aligned=True, 1x1 output) of point-centred square boxes (module docstring).

    Args:
        features: (B, C, H, W) feature map.
        uv: (B, P, 2) points as (u, v) input-image pixels, top-left pixel centre at (0, 0).
        spatial_scale: feature pixels per input pixel (``feature_W / image_W``).
        box_size: box side in input pixels (0: bilinear sample at the point).
        sampling_ratio: samples per box side (>= 1; RoIAlign's adaptive 0 is not supported, it
            would give 0 for a zero-size box).

    Returns:
        (B, P, C) features, differentiable w.r.t. ``features`` and ``uv``.
    """
    spatial_scale, box_size, sampling_ratio = _check(
        features, uv, spatial_scale, box_size, sampling_ratio
    )
    height, width = features.shape[-2:]
    uv = uv.to(features.dtype)
    x, y = _sample_coordinates(uv, spatial_scale, box_size, sampling_ratio)  # (B, P, S*S)
    inside = (x >= -1) & (x <= width) & (y >= -1) & (y <= height)
    # grid_sample with align_corners=False maps feature-index coordinate x to (2x + 1) / W - 1;
    # border padding clamps to [0, size - 1], which is exactly RoIAlign's clamping; the mask then
    # zeroes the samples RoIAlign treats as outside.
    grid = torch.stack([(2 * x + 1) / width - 1, (2 * y + 1) / height - 1], dim=-1)
    sampled = F.grid_sample(
        features, grid, mode="bilinear", padding_mode="border", align_corners=False
    )  # (B, C, P, S*S)
    sampled = sampled * inside[:, None].to(sampled.dtype)
    return sampled.mean(dim=-1).transpose(1, 2)


def _bilinear_naive(fmap: torch.Tensor, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """RoIAlign's bilinear_interpolate, line by line: fmap (C, H, W), scalars y, x -> (C,)."""
    height, width = fmap.shape[-2:]
    if y.item() < -1.0 or y.item() > height or x.item() < -1.0 or x.item() > width:
        return fmap[:, 0, 0] * 0.0  # zero, still attached to the graph (zero gradient)
    if y.item() <= 0:
        y = torch.zeros_like(y)
    if x.item() <= 0:
        x = torch.zeros_like(x)
    y_low, x_low = int(y.item()), int(x.item())  # truncation == floor here (y, x >= 0)
    if y_low >= height - 1:
        y_high = y_low = height - 1
        y = torch.full_like(y, float(y_low))
    else:
        y_high = y_low + 1
    if x_low >= width - 1:
        x_high = x_low = width - 1
        x = torch.full_like(x, float(x_low))
    else:
        x_high = x_low + 1
    ly, lx = y - y_low, x - x_low
    hy, hx = 1 - ly, 1 - lx
    return (
        hy * hx * fmap[:, y_low, x_low]
        + hy * lx * fmap[:, y_low, x_high]
        + ly * hx * fmap[:, y_high, x_low]
        + ly * lx * fmap[:, y_high, x_high]
    )


def roi_align_points_naive(
    features: torch.Tensor,
    uv: torch.Tensor,
    spatial_scale: float,
    box_size: float = 0.0,
    sampling_ratio: int = 1,
) -> torch.Tensor:
    """Reference twin of :func:`roi_align_points`: Python loops over batch, points and samples,
    following torchvision's RoIAlign CPU code (aligned=True, output 1x1) rule by rule."""
    spatial_scale, box_size, sampling_ratio = _check(
        features, uv, spatial_scale, box_size, sampling_ratio
    )
    uv = uv.to(features.dtype)
    out = []
    for b in range(features.shape[0]):
        row = []
        for p in range(uv.shape[1]):
            u, v = uv[b, p, 0], uv[b, p, 1]
            # Box in RoIAlign coordinates (pixel j covers [j, j + 1)), then aligned=True.
            roi_start_w = (u + 0.5 - box_size / 2) * spatial_scale - 0.5
            roi_start_h = (v + 0.5 - box_size / 2) * spatial_scale - 0.5
            bin_size = box_size * spatial_scale  # one output bin covers the whole box
            total = features[b, :, 0, 0] * 0.0
            for iy in range(sampling_ratio):
                y = roi_start_h + (iy + 0.5) * bin_size / sampling_ratio
                for ix in range(sampling_ratio):
                    x = roi_start_w + (ix + 0.5) * bin_size / sampling_ratio
                    total = total + _bilinear_naive(features[b], y, x)
            row.append(total / (sampling_ratio * sampling_ratio))
        out.append(torch.stack(row) if row else features.new_zeros((0, features.shape[1])))
    return torch.stack(out)
