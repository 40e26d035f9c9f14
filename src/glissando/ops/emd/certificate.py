"""Duality certificate of an assignment (the lower bound every auction path stops on).

For any prices p (one per object), weak LP duality gives lower bounds of the optimal total cost
``OPT = min_perm sum_i C[i, perm(i)]``:

    D_rows = sum_i u_i - sum_j p_j,        u_i = min_j (C[i, j] + p_j)
    D_cols = sum_i u_i + sum_j min_i (C[i, j] - u_i)    (the column tightening, >= D_rows)

so ``P - D <= rel_tol * D`` for an assignment of total P proves ``P <= (1 + rel_tol) OPT``,
whatever produced the assignment. Sums are float64 over float32 costs.
"""

from __future__ import annotations

import torch

# Clouds per reduction chunk: at most this many cost entries in one temporary (2^26 float32 =
# 256 MiB), so a B=32, N=2048 batch does not allocate a second (B, N, N) tensor at once.
_CHUNK_ENTRIES = 1 << 26


def row_best(cost: torch.Tensor, price: torch.Tensor) -> torch.Tensor:
    """``u[b, i] = min_j (cost[b, i, j] + price[b, j])``: (B, N, N), (B, N) -> (B, N), cost's
    dtype (each person's cheapest reduced cost over all objects)."""
    batch, n, _ = cost.shape
    step = max(1, _CHUNK_ENTRIES // max(1, n * n))
    parts = [
        (cost[b : b + step] + price[b : b + step, None, :]).amin(dim=2)
        for b in range(0, batch, step)
    ]
    return torch.cat(parts) if parts else cost.new_zeros((0, n))


def tightened_dual(cost: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
    """``D_cols = sum_i u_i + sum_j min_i (cost[b, i, j] - u_i)``: (B, N, N), (B, N) -> (B,)
    float64, with u = ``best`` (any u gives a lower bound; ``row_best``'s is the tight one)."""
    batch, n, _ = cost.shape
    step = max(1, _CHUNK_ENTRIES // max(1, n * n))
    cols = [
        (cost[b : b + step] - best[b : b + step, :, None]).amin(dim=1).double().sum(dim=1)
        for b in range(0, batch, step)
    ]
    col_total = torch.cat(cols) if cols else cost.new_zeros((0,), dtype=torch.float64)
    return best.double().sum(dim=1) + col_total


def dual_bound(cost: torch.Tensor, price: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Best of the two lower bounds above for prices ``price``: (B, N, N), (B, N) ->
    (u (B, N), D (B,) float64)."""
    best = row_best(cost, price)
    rows = best.double().sum(dim=1) - price.double().sum(dim=1)
    return best, torch.maximum(rows, tightened_dual(cost, best))
