"""Glissando: category-level 6D pose, metric size and 3D shape from a single RGB image.

Implements Glissando-Net (pose and shape from one RGB crop, a point-cloud VAE used only in
training). Conventions (OpenCV camera frame, NOCS canonical frame, ``x_cam = s R x + t``) are
documented in ``docs/conventions.md``.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["Predictor", "__version__"]


def __getattr__(name: str):
    # Lazy so that `import glissando` (and the CLI's start-up) does not import torch.
    if name == "Predictor":
        from glissando.predict import Predictor

        return Predictor
    raise AttributeError(f"module 'glissando' has no attribute {name!r}")
