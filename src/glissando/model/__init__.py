"""Glissando-Net in pure PyTorch (`nn.Module`s, no training framework): see docs/model.md.

- `GlissandoConfig`: the architecture and its ablation switches (JSON-serialisable).
- `GlissandoNet(config)(image, K_crop, ...)` -> `GlissandoOutput`.
- `parameter_breakdown(model)`, `format_parameter_breakdown`: per-module parameter counts.
- `fast_inference(model)`: an inference-only copy, numerically equal to 1e-5.
"""

from __future__ import annotations

from glissando.model.config import GlissandoConfig
from glissando.model.fast import FastGlissandoNet, fast_inference
from glissando.model.glissando import (
    GlissandoNet,
    GlissandoOutput,
    format_parameter_breakdown,
    parameter_breakdown,
    predicted_category_ids,
)
from glissando.model.heads import decode_translation, encode_translation

__all__ = [
    "FastGlissandoNet",
    "GlissandoConfig",
    "GlissandoNet",
    "GlissandoOutput",
    "decode_translation",
    "encode_translation",
    "fast_inference",
    "format_parameter_breakdown",
    "parameter_breakdown",
    "predicted_category_ids",
]
