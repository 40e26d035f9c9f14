"""Compiled nearest-neighbour search for CPU tensors (`nearest_neighbor_indices(search="numba")`,
the default for CPU tensors where numba imports).

For every point of ``x`` the index of the nearest point of ``y`` by the explicit squared
distance ``(x0 - y0)^2 + (x1 - y1)^2 + (x2 - y2)^2`` in the input dtype, the first (lowest) index
among exact ties: the definition of the naive twin, computed point by point instead of through
the matrix-product expansion, so no candidate re-check is needed. Why: the clouds have three
coordinates, so the expansion is a matrix product with an inner dimension of 3, which BLAS runs
far below its peak, and the top-4 selection after it costs as much again; for the demo's
Chamfer loss (32 clouds of 512 points, both directions, 2 AVX2 threads) this kernel took 8.0 ms
against 65.9 ms (docs/ops.md, `benchmarks/bench_ops.py --only chamfer`).

The clouds of a batch are split across ``torch.get_num_threads()`` threads (the kernel
releases the GIL), so a run limited to one thread stays on one.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from glissando.ops import compiled

__all__ = ["available", "nearest_indices_cpu"]


def available() -> bool:
    """Whether the compiled search can run (numba imports; without it
    `nearest_neighbor_indices` uses ``"topk"``)."""
    return compiled.numba is not None


@compiled.njit
def _nearest_rows(x, y_t, out, distances):
    """``x (B, N, 3)``, ``y_t (B, 3, M)`` (contiguous rows of coordinates), ``out (B, N)``
    int64, ``distances (M,)`` scratch of the input dtype. The distance row is written first (a
    loop LLVM vectorises), then scanned for its first minimum."""
    batch, n = x.shape[0], x.shape[1]
    m = y_t.shape[2]
    for b in range(batch):
        for i in range(n):
            x0, x1, x2 = x[b, i, 0], x[b, i, 1], x[b, i, 2]
            for j in range(m):
                d0 = x0 - y_t[b, 0, j]
                d1 = x1 - y_t[b, 1, j]
                d2 = x2 - y_t[b, 2, j]
                distances[j] = d0 * d0 + d1 * d1 + d2 * d2
            best = distances[0]
            at = 0
            for j in range(1, m):
                if distances[j] < best:
                    best = distances[j]
                    at = j
            out[b, i] = at


def nearest_indices_cpu(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``x (B, N, 3)``, ``y (B, M, 3)`` CPU float tensors of one dtype -> ``(B, N)`` int64
    indices into ``y`` (module docstring). The caller checks shapes and dtypes."""
    if not available():  # pragma: no cover - the caller asks `available()` first
        raise RuntimeError("nearest_indices_cpu needs numba")
    x_np = np.ascontiguousarray(x.detach().numpy())
    y_t = np.ascontiguousarray(y.detach().numpy().transpose(0, 2, 1))
    batch = x_np.shape[0]
    out = np.empty((batch, x_np.shape[1]), dtype=np.int64)
    if out.size == 0:
        return torch.from_numpy(out)
    threads = max(1, min(torch.get_num_threads(), batch))

    def run(bounds: tuple[int, int]) -> None:
        lo, hi = bounds
        scratch = np.empty(y_t.shape[2], dtype=x_np.dtype)
        _nearest_rows(x_np[lo:hi], y_t[lo:hi], out[lo:hi], scratch)

    edges = np.linspace(0, batch, threads + 1).round().astype(int)
    chunks = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    if len(chunks) > 1:
        with ThreadPoolExecutor(max_workers=len(chunks)) as pool:
            list(pool.map(run, chunks))
    else:
        run(chunks[0])
    return torch.from_numpy(out)
