"""Checks shared by the loader tests on the crops a dataset yields."""

from __future__ import annotations

import numpy as np

from glissando import geometry


def mask_hit_fraction(sample, points: np.ndarray) -> float:
    """Fraction of canonical ``points``, posed by the sample's s, R, t and projected with its
    ``K_crop``, that land on the sample's 128 x 128 ``mask`` (points outside the crop miss)."""
    x = geometry.transform_points(
        points,
        sample["R"].numpy(),
        sample["t"].numpy(),
        float(sample["s"]),
    )
    uv = np.rint(geometry.project_points(x, sample["K_crop"].numpy())).astype(int)
    inside = (uv >= 0).all(1) & (uv < 128).all(1)
    hits = np.zeros(len(uv), bool)
    hits[inside] = sample["mask"].numpy()[uv[inside, 1], uv[inside, 0]] > 0
    return hits.mean()
