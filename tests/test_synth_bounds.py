"""The size and depth bound of masked crops of generated objects (glissando.synth.bounds)."""

from __future__ import annotations

import numpy as np
import pytest

from glissando.errors import UserError
from glissando.synth.bounds import (
    best_constant_size,
    scale_error_bound,
    translation_error_bound_cm,
)
from glissando.synth.generate import METRIC_DIAGONAL_RANGE


@pytest.mark.parametrize("category", sorted(METRIC_DIAGONAL_RANGE))
def test_the_closed_form_bound_is_the_monte_carlo_minimum(category):
    a, b = METRIC_DIAGONAL_RANGE[category]
    s = np.random.default_rng(0).uniform(a, b, 400_000)
    c = best_constant_size(category)
    error = np.abs(c / s - 1).mean()
    assert error == pytest.approx(scale_error_bound(category), abs=2e-3)
    # Every other constant does worse (the minimum is the geometric mean, not the mean).
    for other in (0.97 * c, 1.03 * c, (a + b) / 2, np.exp(np.log(s).mean())):
        if abs(other - c) > 1e-3 * c:
            assert np.abs(other / s - 1).mean() > error


def test_translation_bound_scales_with_distance_and_size_error():
    ranges = {"thing": (0.1, 0.4)}  # c* = 0.2
    t = np.array([[0.0, 0.0, 0.5], [0.3, 0.0, 0.4], [0.0, 0.0, 1.0]])
    s = np.array([0.2, 0.1, 0.4])
    bound = translation_error_bound_cm(t, s, "thing", ranges)
    np.testing.assert_allclose(bound, [0.0, 50.0 * 1.0, 100.0 * 0.5])
    with pytest.raises(UserError, match="no generator size range"):
        scale_error_bound("teapot")
    with pytest.raises(ValueError, match="one row each"):
        translation_error_bound_cm(t, s[:2], "thing", ranges)
