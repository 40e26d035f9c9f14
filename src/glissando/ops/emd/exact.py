"""Exact EMD assignment: ``scipy.optimize.linear_sum_assignment`` on float64 distances, the
clouds of a batch on a thread pool (scipy releases the GIL; measured 1.8x on 2 cores, N=2048)."""

from __future__ import annotations

import numpy as np
import torch

from glissando.ops.emd._common import _map_on_threads


def _exact_one(cost: np.ndarray) -> np.ndarray:
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(cost.shape[0], dtype=np.int64)
    perm[rows] = cols
    return perm


def _exact_assignment(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    from scipy.spatial.distance import cdist

    xs = x.detach().cpu().to(torch.float64).numpy()
    ys = y.detach().cpu().to(torch.float64).numpy()
    costs = [cdist(xs[b], ys[b]) for b in range(xs.shape[0])]
    perms = _map_on_threads(_exact_one, costs)
    return torch.from_numpy(np.stack(perms)).to(x.device)
