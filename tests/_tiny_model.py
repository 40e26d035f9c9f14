"""A small, slightly perturbed Glissando-Net shared by the inference and export tests, and the
training checkpoint of an untrained model that the evaluation tests read."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from glissando.model import GlissandoConfig, GlissandoNet

#: The pose options beyond the paper, all on (docs/model.md, "Pose options"), for the tests of
#: the export and the training step; ``rotation_repr`` is the tests' parameter.
POSE_OPTIONS = {
    "num_categories": 6,
    "category_input": True,
    "rotation_frame": "allocentric",
    "pose_prior": True,
    "pose_head": "image",
    "image_pose_source": "feature1",
}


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


def write_untrained_checkpoint(path: Path, config: Mapping, categories: Sequence[str]) -> Path:
    """Writes at ``path`` a training checkpoint (docs/internals.md's layout, as `glissando train`
    saves it) of a randomly initialised (seed 0) model built from the resolved training config
    ``config``'s ``model`` section, with ``config`` as its training config; returns ``path``."""
    from glissando.train.config import model_config_from

    model_config = model_config_from(config["model"])
    torch.manual_seed(0)
    net = GlissandoNet(model_config)
    torch.save(
        {
            "state_dict": {f"model.{k}": v for k, v in net.state_dict().items()},
            "hyper_parameters": {
                "model": model_config.to_dict(),
                "categories": list(categories),
                "train": config,
            },
        },
        path,
    )
    return path
