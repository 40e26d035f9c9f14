"""RoIAlign at points: grid_sample version against the line-by-line RoIAlign reference."""

from __future__ import annotations

import pytest
import torch

from glissando.ops import roi_align_points, roi_align_points_naive


def _inputs(seed: int, batch: int, channels: int, height: int, width: int, scale: float, n: int):
    g = torch.Generator().manual_seed(seed)
    image_w, image_h = width / scale, height / scale
    # Points from 8 pixels outside the image to 8 pixels beyond it: exercises every border rule.
    span = torch.tensor([image_w + 16.0, image_h + 16.0], dtype=torch.float64)
    uv = torch.rand(batch, n, 2, generator=g, dtype=torch.float64) * span - 8.0
    features = torch.randn(batch, channels, height, width, generator=g, dtype=torch.float64)
    return features, uv


def _run(fn, features, uv, *args):
    f = features.clone().requires_grad_()
    u = uv.clone().requires_grad_()
    out = fn(f, u, *args)
    weights = torch.linspace(-1.0, 2.0, out.numel(), dtype=out.dtype).reshape(out.shape)
    (out * weights).sum().backward()
    grad_uv = u.grad if u.grad is not None else torch.zeros_like(u)
    return out.detach(), f.grad, grad_uv


@pytest.mark.parametrize("box_size", [0.0, 3.0, 9.5])
@pytest.mark.parametrize("sampling_ratio", [1, 2])
def test_roi_matches_loop_reference_values_and_gradients(box_size, sampling_ratio):
    for seed in range(6):
        batch, channels = 1 + seed % 3, 1 + seed % 4
        height, width = [(1, 1), (4, 7), (9, 5), (16, 16), (2, 11), (6, 3)][seed]
        scale = [1.0, 0.5, 0.25, 0.125, 1 / 3, 2.0][seed]
        features, uv = _inputs(seed, batch, channels, height, width, scale, n=12)
        args = (scale, box_size, sampling_ratio)
        fast = _run(roi_align_points, features, uv, *args)
        ref = _run(roi_align_points_naive, features, uv, *args)
        assert fast[0].shape == (batch, 12, channels)
        for a, b in zip(fast, ref):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_roi_convention_pixel_centres():
    # Feature map = its own x index, so the sampled value *is* the feature x coordinate.
    height, width = 4, 6
    ramp = torch.arange(width, dtype=torch.float64).expand(1, 1, height, width).contiguous()
    # Scale 1: image pixel centre u lands on feature pixel centre u.
    uv = torch.tensor([[[2.0, 1.0], [4.25, 3.0]]], dtype=torch.float64)
    assert roi_align_points(ramp, uv, 1.0)[0, :, 0].tolist() == pytest.approx([2.0, 4.25])
    # Scale 1/2: (u + 0.5) * 0.5 - 0.5; image pixels 2 and 3 both belong to feature pixel 1,
    # and their centres straddle its centre: u=2 -> 0.75, u=3 -> 1.25, u=2.5 -> 1.
    uv = torch.tensor([[[2.0, 0.0], [3.0, 0.0], [2.5, 0.0]]], dtype=torch.float64)
    assert roi_align_points(ramp, uv, 0.5)[0, :, 0].tolist() == pytest.approx([0.75, 1.25, 1.0])


def test_roi_border_rules():
    height, width = 3, 5
    ones = torch.ones(1, 2, height, width, dtype=torch.float64)
    # Feature x = u at scale 1. x in [-1, 0] clamps to 0 (value 1); x < -1 gives 0; x in
    # [W - 1, W] clamps to W - 1; x > W gives 0. Same for y.
    uv = torch.tensor(
        [[[-1.0, 1.0], [-1.001, 1.0], [5.0, 1.0], [5.001, 1.0], [2.0, -1.0], [2.0, 3.001]]],
        dtype=torch.float64,
    )
    expected = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0]
    for fn in (roi_align_points, roi_align_points_naive):
        assert fn(ones, uv, 1.0)[0, :, 0].tolist() == pytest.approx(expected)
    # A 4-pixel box at the left edge with 4x4 samples: sample x = -2.5 + {0.5, 1.5, 2.5, 3.5}
    # = {-2, -1, 0, 1}: 3 of 4 columns count, so the mean of ones is 0.75.
    box = roi_align_points(ones, torch.tensor([[[-0.5, 1.0]]], dtype=torch.float64), 1.0, 4, 4)
    assert box[0, 0, 0].item() == pytest.approx(0.75)


def test_roi_box_mean_of_linear_ramp_is_value_at_centre():
    ramp = torch.arange(32, dtype=torch.float32).expand(2, 3, 16, 32).contiguous()
    uv = torch.tensor([[[30.0, 12.0]], [[41.0, 20.0]]])
    centre = roi_align_points(ramp, uv, 0.5)
    for sampling_ratio in (1, 2, 3):
        boxed = roi_align_points(ramp, uv, 0.5, box_size=6.0, sampling_ratio=sampling_ratio)
        torch.testing.assert_close(boxed, centre)


def test_roi_errors():
    features, uv = _inputs(0, 2, 3, 4, 4, 1.0, n=5)
    with pytest.raises(ValueError, match=r"features must have shape \(B, C, H, W\)"):
        roi_align_points(features[0], uv, 1.0)
    with pytest.raises(ValueError, match=r"uv must have shape \(B, P, 2\)"):
        roi_align_points(features, uv[..., :1], 1.0)
    with pytest.raises(ValueError, match=r"same batch size, got 2 and 1"):
        roi_align_points(features, uv[:1], 1.0)
    with pytest.raises(ValueError, match=r"spatial_scale must be a positive"):
        roi_align_points(features, uv, 0.0)
    with pytest.raises(ValueError, match=r"box_size must be a finite number >= 0"):
        roi_align_points(features, uv, 1.0, box_size=-2)
    with pytest.raises(ValueError, match=r"sampling_ratio must be a positive integer"):
        roi_align_points(features, uv, 1.0, sampling_ratio=0)
    bad = uv.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"uv contains 1 non-finite"):
        roi_align_points(features, bad, 1.0)
