"""A small, slightly perturbed Glissando-Net shared by the inference and export tests."""

from __future__ import annotations

import torch

from glissando.model import GlissandoConfig, GlissandoNet


def perturbed_tiny_model(**overrides) -> GlissandoNet:
    """``GlissandoConfig.tiny()`` (with ``overrides`` of its fields) in eval mode with weights
    perturbed by 0.01 * N(0, 1).

    Slightly perturbed weights make outputs depend clearly on the input; larger perturbations
    make the network ill-conditioned (float32 rounding amplified ~100x). tiny() normalises groups
    of 2 channels, which amplifies float32 rounding (kernels then differ by up to ~1e-4); groups
    of >= 4 channels keep the comparisons ~40x inside 1e-4.
    """
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(gn_min_group_channels=4, **overrides)
    net = GlissandoNet(config).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return net
