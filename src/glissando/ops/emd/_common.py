"""Constants and helpers shared by the EMD solvers (``glissando.ops.emd``'s modules)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import torch

from glissando.ops._checks import check_points, check_same_batch

# Added inside the square root of matched distances: a finite (zero) gradient at coincident
# points, a bias of at most 1e-6 on the value.
_SQRT_EPS = 1e-12
_METHODS = ("auction", "exact")
_CPU_PATHS = ("numba", "numpy", "torch")
# Every auction path floors eps at this fraction of the largest cost (float32 prices in the
# vectorised paths stay meaningful; below it the clouds nearly coincide and the bound is not
# proved).
_EPS_FLOOR = 1e-5
_SCALE_FACTOR = 5.0  # eps shrinks by this factor per phase
_MAX_ROUNDS = 1_000_000  # safety limit on bidding rounds (x N single bids when compiled)
# CPU paths: an intermediate phase's eps for which the certificate usually succeeds.
_TARGET_FACTOR = 2.5
# First-phase eps of the vectorised paths: max cost / this.
_START_DIVISOR = 4.0


def _check(x: torch.Tensor, y: torch.Tensor, method: str) -> None:
    check_points("x", x)
    check_points("y", y)
    check_same_batch("x", x, "y", y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"EMD needs clouds of equal size, got x with N={x.shape[1]} and y with N={y.shape[1]} "
            "points (resample one of them, or use chamfer_distance)"
        )
    if x.dtype != y.dtype:
        raise ValueError(f"x and y must have the same dtype, got {x.dtype} and {y.dtype}")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")


def _map_on_threads(function, items) -> list:
    """``[function(item) for item in items]`` on a thread pool of up to ``os.cpu_count()``
    threads (the per-cloud solvers release the GIL: scipy's LSAP and the numba kernels)."""
    items = list(items)
    workers = min(len(items), os.cpu_count() or 1)
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(function, items))
    return [function(item) for item in items]
