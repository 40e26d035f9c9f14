"""Compiled CPU auction (``cpu_path="numba"``, the default on CPU): a sequential (Gauss-Seidel)
forward auction per cloud over full rows with eps-scaling and the duality certificate, the
clouds on a thread pool (the kernels release the GIL); see docs/ops.md, "Compiled CPU path"."""

from __future__ import annotations

import numpy as np
import torch

# Where numba does not import the numpy auction stands in (``auction_cpu_path()``); the kernels
# below are then plain functions, never called.
from glissando.ops.compiled import njit as _njit
from glissando.ops.emd._common import (
    _EPS_FLOOR,
    _MAX_ROUNDS,
    _SCALE_FACTOR,
    _TARGET_FACTOR,
    _map_on_threads,
)

# First-phase eps of the compiled path: max cost / this (the numpy path starts at / 4).
# Measured per cloud, one thread, the benchmark's clouds: N=512 2.8-3.6 ms against 3.2-3.8 ms
# with / 4, N=2048 46-71 ms against 60-85 ms (3 phases instead of 4); / 20 and / 60 were within
# noise of / 30, / 120 slower; scale factors 4-10 and target factors 2-3 within noise.
_NUMBA_START_DIVISOR = 30.0
# Reduced costs are scanned in this many interleaved lanes: per-lane min / second-min / arg-min
# updates are independent selects that LLVM vectorises, which it does not do for one running
# minimum without fast-math (measured: 1.4-1.5x faster scans at N=512 and 2048).
_LANES = 16


@_njit
def _nb_best_two(row, price, lo, hi, at):
    """Cheapest and second-cheapest reduced cost ``row[j] + price[j]`` of one person.

    Args: row (N,) float32 costs, price (N,) float64; lo, hi (_LANES,) float64 and at (_LANES,)
    int64 are scratch. Returns (j1, b1, b2): the cheapest object (lowest index among ties), its
    reduced cost b1 and the lowest reduced cost b2 over the other objects (b2 == b1 on a tie,
    inf when N = 1).
    """
    n = row.shape[0]
    blocks = n // _LANES if n >= 4 * _LANES else 0  # short rows: the plain loop below only
    for lane in range(_LANES):
        lo[lane] = np.inf
        hi[lane] = np.inf
        at[lane] = 0
    for block in range(blocks):
        base = block * _LANES
        for lane in range(_LANES):
            r = row[base + lane] + price[base + lane]
            low = lo[lane]
            displaced = r if r > low else low
            hi[lane] = displaced if displaced < hi[lane] else hi[lane]
            at[lane] = block if r < low else at[lane]
            lo[lane] = r if r < low else low
    first, second, best = np.inf, np.inf, 0
    for lane in range(_LANES):
        r = lo[lane]
        j = at[lane] * _LANES + lane
        if r < first or (r == first and j < best):
            second = first if first < hi[lane] else hi[lane]
            first, best = r, j
        else:
            second = r if r < second else second
            second = hi[lane] if hi[lane] < second else second
    for j in range(blocks * _LANES, n):
        r = row[j] + price[j]
        if r < second:
            if r < first:
                second, first, best = first, r, j
            else:
                second = r
    return best, first, second


@_njit
def _nb_auction(cost, rel_tol, scale_factor, start_divisor, target_factor, max_bids):
    """Compiled auction of one cloud (``auction_assignment`` with ``cpu_path="numba"``).

    Forward Gauss-Seidel auction (one bid at a time, each reading the person's full row) with
    eps-scaling. Person i bids for its cheapest object j1 under reduced costs ``C[i, j] + p[j]``
    and raises its price by (second cheapest - cheapest) + eps, evicting the previous owner;
    afterwards i is within eps of its best object (eps-complementary slackness), and that stays
    true while i keeps j1, because prices only rise. After each phase (everyone assigned):
    primal P = sum_i C[i, perm[i]], dual ``D = sum_i u_i - sum_j p_j`` with u_i = min_j
    (C[i, j] + p[j]) (a lower bound of the optimum for any prices; near the end also its
    column tightening ``sum_i u_i + sum_j min_i (C[i, j] - u_i)``), all in float64 sums. The
    cloud stops when ``P - D_best <= rel_tol * D_best`` or when the phase's eps was at most
    ``rel_tol * D_best / N`` (then P <= OPT + N eps <= (1 + rel_tol) OPT); else eps shrinks and
    only the persons violating eps-CS for the new eps are unassigned.

    Args:
        cost: (N, N) float32 C-contiguous, finite, >= 0.
        rel_tol, scale_factor: as in ``auction_assignment``.
        start_divisor: first eps = max cost / start_divisor.
        target_factor: the phase that would land just above the guaranteed eps lands on
            target_factor x it instead (``_TARGET_FACTOR``).
        max_bids: safety limit on the number of bids.

    Returns:
        ((N,) int64 permutation, person i gets object perm[i]; status: 0, or 1 when max_bids
        was exceeded and the permutation is incomplete).
    """
    n = cost.shape[0]
    assign = np.full(n, -1, np.int64)
    if n == 1:
        assign[0] = 0
        return assign, 0
    # float64 prices: an increment of eps >= 1e-5 x max cost on a price of a few max costs is
    # kept to ~1e-11 of eps (float32 prices, as in the vectorised paths: to ~1% of eps).
    price = np.zeros(n)
    owner = np.full(n, -1, np.int64)
    row_best = np.empty(n)
    col_best = np.full(n, np.inf)
    stack = np.empty(n, np.int64)
    lo, hi, at = np.empty(_LANES), np.empty(_LANES), np.empty(_LANES, np.int64)
    max_cost = 0.0
    row_min_total = 0.0
    for i in range(n):
        row_min = np.inf
        for j in range(n):
            c = np.float64(cost[i, j])
            max_cost = c if c > max_cost else max_cost
            row_min = c if c < row_min else row_min
            col_best[j] = c if c < col_best[j] else col_best[j]
        row_min_total += row_min
    if max_cost == 0.0:  # all costs 0: any permutation is optimal (and eps would be 0)
        for i in range(n):
            assign[i] = i
        return assign, 0
    # Lower bounds of the optimal total: each person pays at least its row minimum, each object
    # is paid at least its column minimum.
    dual_best = max(row_min_total, col_best.sum())
    eps_floor = _EPS_FLOOR * max_cost  # nearly coincident clouds: the bound is not proved below it
    eps = max(max_cost / start_divisor, eps_floor)
    bids = 0
    while True:
        top = 0
        for i in range(n - 1, -1, -1):
            if assign[i] < 0:
                stack[top] = i
                top += 1
        while top > 0:  # last in, first out: an evicted person bids again at once
            top -= 1
            person = stack[top]
            best, first, second = _nb_best_two(cost[person], price, lo, hi, at)
            price[best] += second - first + eps
            previous = owner[best]
            owner[best] = person
            assign[person] = best
            if previous >= 0:
                assign[previous] = -1
                stack[top] = previous
                top += 1
            bids += 1
            if bids > max_bids:
                return assign, 1
        primal = 0.0
        row_total = 0.0
        for i in range(n):
            primal += cost[i, assign[i]]
            _j, first, _second = _nb_best_two(cost[i], price, lo, hi, at)
            row_best[i] = first
            row_total += first
        dual = row_total - price.sum()
        # The column pass tightens the dual (~2x smaller gap) for one more pass over C; only
        # worth it near the end.
        if n * eps <= 6.0 * rel_tol * max(dual, dual_best):
            col_best[:] = np.inf
            for i in range(n):
                u = row_best[i]
                for j in range(n):
                    v = cost[i, j] - u
                    col_best[j] = v if v < col_best[j] else col_best[j]
            dual = max(dual, row_total + col_best.sum())
        dual_best = max(dual_best, dual)
        eps_min = max(rel_tol * dual_best / n, eps_floor)
        if primal - dual_best <= rel_tol * dual_best or eps <= eps_min * (1.0 + 1e-6):
            return assign, 0
        target = target_factor * eps_min
        new_eps = eps / scale_factor
        if new_eps < 3.0 * target:
            new_eps = target  # land on the target instead of a phase just above it
        if eps <= target * (1.0 + 1e-6):
            new_eps = eps_min  # the target phase was not certified: the guaranteed eps
        eps = max(new_eps, eps_min)
        for i in range(n):
            j = assign[i]
            if cost[i, j] + price[j] > row_best[i] + eps:
                assign[i] = -1
                owner[j] = -1


@_njit
def _nb_auction_points(x, y, rel_tol, scale_factor, start_divisor, target_factor, max_bids):
    """``_nb_auction`` on the Euclidean distances between x (N, 3) and y (N, 3), float64:
    differences and square roots in float64 (no expansion rounding, no need to centre), stored
    as float32 (one (N, N) matrix per call, i.e. per thread)."""
    n = x.shape[0]
    y_t = np.ascontiguousarray(y.T)  # (3, N): contiguous inner loop
    cost = np.empty((n, n), np.float32)
    for i in range(n):
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        for j in range(n):
            d0 = x0 - y_t[0, j]
            d1 = x1 - y_t[1, j]
            d2 = x2 - y_t[2, j]
            cost[i, j] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return _nb_auction(cost, rel_tol, scale_factor, start_divisor, target_factor, max_bids)


def _solve_clouds(solve, batch: int, max_bids: int) -> np.ndarray:
    """Runs ``solve(b) -> (perm, status)`` for every cloud (`_map_on_threads`); (B, N) int64."""
    results = _map_on_threads(solve, range(batch))
    if any(status != 0 for _, status in results):
        raise RuntimeError(f"auction did not converge in {max_bids} bids")
    return np.stack([perm for perm, _ in results])


def _numba_settings(rel_tol: float, scale_factor: float, max_rounds: int, n: int) -> tuple:
    # Fixed argument types: an int passed for a float would compile a second specialisation.
    max_bids = int(max_rounds) * n
    return (
        float(rel_tol),
        float(scale_factor),
        float(_NUMBA_START_DIVISOR),
        float(_TARGET_FACTOR),
        max_bids,
    )


def _auction_numba(
    cost: np.ndarray, rel_tol: float, scale_factor: float, max_rounds: int
) -> np.ndarray:
    """Compiled auction of (B, N, N) float32 C-contiguous costs -> (B, N) int64."""
    batch, n, _ = cost.shape
    settings = _numba_settings(rel_tol, scale_factor, max_rounds, n)
    return _solve_clouds(lambda b: _nb_auction(cost[b], *settings), batch, settings[-1])


def _auction_numba_points(
    x: torch.Tensor, y: torch.Tensor, rel_tol: float, scale_factor: float = _SCALE_FACTOR
) -> np.ndarray:
    """Compiled auction from points (B, N, 3), (B, N, 3) -> (B, N) int64; each thread builds
    its cloud's distance matrix (no (B, N, N) tensor)."""
    xs = x.detach().cpu().to(torch.float64).contiguous().numpy()
    ys = y.detach().cpu().to(torch.float64).contiguous().numpy()
    batch, n, _ = xs.shape
    if batch == 0:
        return np.zeros((0, n), dtype=np.int64)
    settings = _numba_settings(rel_tol, scale_factor, _MAX_ROUNDS, n)
    return _solve_clouds(lambda b: _nb_auction_points(xs[b], ys[b], *settings), batch, settings[-1])
