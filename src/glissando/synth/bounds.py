"""What one masked crop of a generated object can reveal of its metric size and depth.

The generator (:mod:`glissando.synth.generate`) draws each object's metric bbox diagonal ``s``
uniformly in a per-category range (:data:`glissando.synth.generate.METRIC_DIAGONAL_RANGE`),
independently of its shape, materials and pose. A masked crop is resized to a fixed size, so it
shows the object's shape and orientation but not ``s``: the same image results from an object
``k`` times larger at ``k`` times the depth (the scale-depth ambiguity). The best any predictor of
a masked crop can do is therefore a per-category constant ``c`` for the size, and the depth
follows: the crop fixes ``z / s``, so ``t_hat = t c / s``.

- Scale error ``|c / s - 1|`` (the evaluation's ``scale_err_pct / 100``): its expectation under
  ``s ~ U[a, b]`` is smallest at the geometric mean ``c* = sqrt(a b)`` (the derivative
  ``(ln(c / a) - ln(b / c)) / (b - a)`` vanishes there) and equals
  ``(sqrt(b) - sqrt(a)) / (sqrt(b) + sqrt(a))``.
- Translation error ``|t| |c* / s - 1|`` for an object at ``t`` (metres): an oracle that knows
  the centre's pixel and the ratio ``z / s`` exactly still makes it.

These are bounds for masked crops of generated data only; an unmasked crop can show more (the
supporting plane's texture has a metric scale of its own).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from glissando.errors import UserError


def _size_range(category: str, ranges: Mapping[str, tuple[float, float]] | None):
    if ranges is None:
        from glissando.synth.generate import METRIC_DIAGONAL_RANGE

        ranges = METRIC_DIAGONAL_RANGE
    if category not in ranges:
        raise UserError(
            f"size bound: category {category!r} has no generator size range "
            f"(known: {', '.join(sorted(ranges))})"
        )
    a, b = (float(v) for v in ranges[category])
    if not 0 < a <= b:
        raise UserError(f"size bound: range of {category!r} must be 0 < a <= b, got {(a, b)}")
    return a, b


def best_constant_size(
    category: str, ranges: Mapping[str, tuple[float, float]] | None = None
) -> float:
    """``sqrt(a b)`` (metres): the constant size with the lowest expected ``|c / s - 1|``."""
    a, b = _size_range(category, ranges)
    return math.sqrt(a * b)


def scale_error_bound(
    category: str, ranges: Mapping[str, tuple[float, float]] | None = None
) -> float:
    """The lowest expected scale error ``E |c / s - 1|`` (a fraction; x100 for percent) of any
    predictor that cannot see the size: ``(sqrt(b) - sqrt(a)) / (sqrt(b) + sqrt(a))``."""
    a, b = _size_range(category, ranges)
    return (math.sqrt(b) - math.sqrt(a)) / (math.sqrt(b) + math.sqrt(a))


def translation_error_bound_cm(
    translation: np.ndarray,
    scale: np.ndarray,
    category: str,
    ranges: Mapping[str, tuple[float, float]] | None = None,
) -> np.ndarray:
    """Per object, ``100 |t| |c* / s - 1|`` (centimetres): the translation error left by the best
    constant size when everything else (centre pixel, ``z / s``) is exact.

    Args:
        translation: ``(N, 3)`` true translations, metres.
        scale: ``(N,)`` true metric diagonals, metres.
    """
    t = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(scale, dtype=np.float64).reshape(-1)
    if len(t) != len(s):
        raise ValueError(f"translation ({len(t)}) and scale ({len(s)}) must have one row each")
    c = best_constant_size(category, ranges)
    return 100.0 * np.linalg.norm(t, axis=1) * np.abs(c / s - 1.0)
