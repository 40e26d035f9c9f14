"""Point-cloud ops: Chamfer, EMD, Sinkhorn divergence, farthest-point sampling, ball query,
RoIAlign at points (and an ONNX-exportable adaptive average pool).

Every fast op has an obviously-correct twin in the same module (``*_naive``, and ``*_torch`` for
the index ops' GPU path); tests/test_ops_*.py compare values, gradients and indices. Conventions
and measured accuracy: docs/ops.md. Checks that read tensor values (NaN scans, index ranges) run
where :func:`value_checks_enabled` says (by default for CPU tensors only: on an accelerator each
would be a host synchronisation).
"""

from __future__ import annotations

from glissando.ops._checks import (
    VALUE_CHECK_MODES,
    VALUE_CHECKS_ENV,
    value_check_mode,
    value_checks,
    value_checks_enabled,
)
from glissando.ops.chamfer import chamfer_distance, chamfer_distance_naive, nearest_neighbor_indices
from glissando.ops.emd import (
    auction_assignment,
    emd,
    emd_assignment,
    emd_naive,
    matched_distance,
)
from glissando.ops.emd.sinkhorn import sinkhorn_divergence, sinkhorn_divergence_naive
from glissando.ops.hierarchy import build_point_hierarchy
from glissando.ops.pooling import AdaptiveAvgPool2d, adaptive_avg_pool2d, adaptive_avg_pool2d_naive
from glissando.ops.roi import roi_align_points, roi_align_points_naive
from glissando.ops.sampling import (
    ball_query,
    ball_query_naive,
    ball_query_torch,
    farthest_point_sample,
    farthest_point_sample_naive,
    farthest_point_sample_torch,
)

__all__ = [
    "AdaptiveAvgPool2d",
    "adaptive_avg_pool2d",
    "adaptive_avg_pool2d_naive",
    "VALUE_CHECKS_ENV",
    "VALUE_CHECK_MODES",
    "auction_assignment",
    "ball_query",
    "ball_query_naive",
    "ball_query_torch",
    "build_point_hierarchy",
    "chamfer_distance",
    "chamfer_distance_naive",
    "emd",
    "emd_assignment",
    "emd_naive",
    "farthest_point_sample",
    "farthest_point_sample_naive",
    "farthest_point_sample_torch",
    "matched_distance",
    "nearest_neighbor_indices",
    "roi_align_points",
    "roi_align_points_naive",
    "sinkhorn_divergence",
    "sinkhorn_divergence_naive",
    "value_check_mode",
    "value_checks",
    "value_checks_enabled",
]
