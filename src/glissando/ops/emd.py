"""Earth mover's distance between equal-size point clouds (optimal one-to-one matching).

Definition: for clouds x and y of N points each,

    EMD(x, y) = min over permutations p of  (1/N) sum_i |x_i - y_p(i)|

the **mean Euclidean** (not squared) distance of the optimal assignment, in input units.

Two ways to find the assignment (always under ``torch.no_grad``; the loss is then differentiated
through the matched pairs only, ``mean_i sqrt(|x_i - y_p(i)|^2 + 1e-12)``: the tiny constant keeps
the gradient finite where two points coincide and biases the value by at most 1e-6):

- ``method="exact"``: ``scipy.optimize.linear_sum_assignment`` on the float64 distance matrix; the
  reference and the metric (DESIGN section 3). scipy releases the GIL there, so a batch runs on a
  thread pool (measured 1.8x on 2 cores at N=2048).
- ``method="auction"``: Bertsekas' auction algorithm with epsilon scaling, in torch, vectorised
  over the batch (runs on GPU; on CPU the sequential tail of each phase switches to one-bid-at-a-
  time numpy, see ``auction_assignment``). Its result is a permutation whose mean cost is at most
  ``eps_final`` above the optimum (auction theory: total cost within N * eps). We pick
  ``eps_final = max(rel_tol * LB, 1e-5 * max cost)`` with the lower bound
  ``LB = max(mean_i min_j C_ij, mean_j min_i C_ij) <= EMD``, so the relative error is
  **guaranteed** <= ``rel_tol`` (default 1%) unless the clouds nearly coincide (LB below
  1e-3 x the largest distance), up to float32 rounding of the costs. Measured errors are ~50x
  below the bound (docs/ops.md).
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from glissando.ops._checks import check_points, check_same_batch

__all__ = ["emd", "emd_assignment", "emd_naive", "auction_assignment", "matched_distance"]

_SQRT_EPS = 1e-12
# Candidate-stage rounds without a new minimum of unassigned persons before handing over to the
# full-row stage (normal phases set a new minimum every few rounds).
_STALL_ROUNDS = 50
_METHODS = ("auction", "exact")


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
    workers = min(len(costs), os.cpu_count() or 1)
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            perms = list(pool.map(_exact_one, costs))
    else:
        perms = [_exact_one(c) for c in costs]
    return torch.from_numpy(np.stack(perms)).to(x.device)


@torch.no_grad()
def auction_assignment(
    cost: torch.Tensor,
    rel_tol: float = 0.01,
    scale_factor: float = 5.0,
    phase_tail_fraction: float = 0.0,
    sequential_tail: int = 64,
    candidates: int = 32,
    max_rounds: int = 1_000_000,
) -> torch.Tensor:
    """Near-optimal assignment of an equal-size cost matrix by the auction algorithm.

    Jacobi (all unassigned persons bid at once, vectorised over the batch) forward auction with
    epsilon scaling. Savings over the textbook version, none of which weakens the bound:

    - candidate lists: the scaling phases run with each person bidding only over its
      ``candidates`` cheapest objects (a bid reads k columns instead of N); the resulting prices
      and assignment warm-start a final full-row phase at ``eps_final`` that first undoes every
      assignment violating eps-complementary slackness (eps-CS) over all N objects, so the
      guarantee is the dense auction's. (Measured: 2-4x faster at N=2048.)
    - at the start of a scaling phase only the assignments that violate eps-CS for the new
      epsilon are undone; prices are kept;
    - optionally (``phase_tail_fraction > 0``) an intermediate phase ends once at most that
      fraction of every cloud is unassigned (off by default: the leftovers then bid at a
      smaller eps, which measured slower);
    - the tail of a phase, where a few evicted persons bid one after the other in long chains, is
      sequential by nature; once at most ``sequential_tail`` persons bid, CPU tensors switch to a
      Gauss-Seidel loop (one bid at a time, the textbook auction) over numpy views of the same
      memory, because a vectorised round then costs ~25 tensor-op dispatches for a few bids.
      GPU tensors stay in the vectorised loop.

    Every bid keeps eps-CS (over the rows it reads), so at the end the mean cost is within
    ``eps_final`` of the optimum.

    Args:
        cost: (B, N, N) float tensor, cost[b, i, j] >= 0 of matching person i with object j.
        rel_tol: final epsilon as a fraction of the lower bound max(mean row min, mean column
            min) of the optimal mean cost, hence the guaranteed relative error (a floor of 1e-5
            x the largest cost keeps float32 prices meaningful).
        scale_factor: epsilon divisor between phases.
        phase_tail_fraction: unassigned fraction at which an intermediate phase ends.
        sequential_tail: bidder count below which CPU runs switch to Gauss-Seidel bidding.
        candidates: candidate-list length k of the scaling phases (0, 1 or >= N: full rows).
        max_rounds: safety limit on vectorised bidding rounds (RuntimeError when exceeded).

    Returns:
        (B, N) int64 permutation: person i gets object ``perm[b, i]``.
    """
    if cost.ndim != 3 or cost.shape[1] != cost.shape[2]:
        raise ValueError(f"cost must have shape (B, N, N), got {tuple(cost.shape)}")
    if cost.device.type != "cpu":
        return _auction(
            cost,
            rel_tol,
            scale_factor,
            phase_tail_fraction,
            sequential_tail,
            max_rounds,
            candidates,
        )
    # Thousands of tiny tensor ops: OpenMP fork/join would dominate them, and on a loaded
    # machine a descheduled worker thread stalls every op (measured: 20x slower with 2 threads
    # than with 1 on the shared 2-core machine). The few large ops lose little.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _auction(
            cost,
            rel_tol,
            scale_factor,
            phase_tail_fraction,
            sequential_tail,
            max_rounds,
            candidates,
        )
    finally:
        torch.set_num_threads(threads)


def _auction(
    cost: torch.Tensor,
    rel_tol: float,
    scale_factor: float,
    phase_tail_fraction: float,
    sequential_tail: int,
    max_rounds: int,
    candidates: int = 0,
) -> torch.Tensor:
    batch, n, _ = cost.shape
    device = cost.device
    if n == 1:
        return torch.zeros((batch, 1), dtype=torch.int64, device=device)
    cost = cost.to(torch.float32)
    benefit = -cost
    max_cost = cost.amax(dim=(1, 2))  # (B,)
    lower_bound = torch.maximum(cost.amin(dim=2).mean(dim=1), cost.amin(dim=1).mean(dim=1))
    eps_final = torch.clamp(torch.maximum(rel_tol * lower_bound, 1e-5 * max_cost), min=1e-30)
    phase_tail = int(phase_tail_fraction * n)
    use_sequential_tail = device.type == "cpu" and sequential_tail > 0

    # Flat bookkeeping (one extra "trash" slot at index B*N) keeps each bidding round to ~25
    # small tensor ops.
    total = batch * n
    trash = total
    state = _AuctionState(
        price=torch.zeros(total, dtype=torch.float32, device=device),
        assign=torch.full((total + 1,), -1, dtype=torch.int64, device=device),
        owner=torch.full((total + 1,), trash, dtype=torch.int64, device=device),
        batch=batch,
        n=n,
    )
    benefit_rows = benefit.reshape(total, n)
    object_base = (torch.arange(batch, device=device) * n).repeat_interleave(n)[:, None]
    dense_keys = None
    rounds = 0

    def run_phase(rows, keys, eps, stop_at_tail: bool, stall_rounds: int) -> None:
        """Bid until all are assigned, or (``stop_at_tail``) the tail is reached, or the
        unassigned count has not reached a new minimum for ``stall_rounds`` rounds (candidate
        stage: persons whose lists cover too few objects; the full-row stage finishes them)."""
        nonlocal rounds
        fewest, since_fewest = total + 1, 0
        while True:
            bidder = (state.assign[:total] < 0).nonzero().squeeze(1)  # flat keys b * n + i
            count = bidder.numel()
            if count == 0:
                return
            if stop_at_tail and count <= phase_tail * batch:
                if int(torch.bincount(bidder // n).max()) <= phase_tail:
                    return
            if count < fewest:
                fewest, since_fewest = count, 0
            elif since_fewest >= stall_rounds:
                return
            since_fewest += 1
            if use_sequential_tail and count <= sequential_tail:
                # Full rows, also in the candidate stage: with candidate lists alone a set of
                # persons whose lists cover fewer objects than persons would bid forever.
                _gauss_seidel_bids(state, benefit_rows, eps, bidder)
                continue
            rounds += 1
            if rounds > max_rounds:
                raise RuntimeError(f"auction did not converge in {max_rounds} rounds")
            _bid_round(state, bidder, rows, keys, eps)

    def undo_violations(rows, keys, eps) -> None:
        """Unassign the persons violating eps-CS (judged over ``rows``) for the given eps."""
        assigned = state.assign[:total] >= 0
        own_key = torch.where(assigned, state.assign[:total], 0)
        own_value = benefit_rows.gather(1, (own_key % n)[:, None])[:, 0] - state.price[own_key]
        if keys is None:
            best_value = (benefit - state.price.view(batch, 1, n)).amax(dim=2).view(-1)
        else:
            best_value = (rows - state.price[keys]).amax(dim=1)
        person_eps = eps.repeat_interleave(n)
        undo = assigned & (own_value < best_value - person_eps)
        if bool(undo.any()):
            persons = undo.nonzero().squeeze(1)
            state.owner[state.assign[persons]] = trash
            state.assign[persons] = -1

    if 2 <= candidates < n:
        # Stage 1 on candidate lists (each person's nearest objects): bids read k columns instead
        # of N. Its prices and assignment then warm-start the dense last phase below, which
        # re-checks eps-CS over full rows, so the guarantee is that of the dense auction.
        cand = cost.topk(candidates, dim=2, largest=False).indices.reshape(total, candidates)
        cand_rows = benefit_rows.gather(1, cand)
        cand_keys = cand + object_base
        eps = torch.maximum(max_cost / 4.0, eps_final)
        while True:
            run_phase(cand_rows, cand_keys, eps, stop_at_tail=True, stall_rounds=_STALL_ROUNDS)
            if bool((eps <= eps_final).all()):
                break
            eps = torch.maximum(eps / scale_factor, eps_final)
            undo_violations(cand_rows, cand_keys, eps)
        undo_violations(benefit_rows, dense_keys, eps_final)
        run_phase(benefit_rows, dense_keys, eps_final, stop_at_tail=False, stall_rounds=max_rounds)
        return (state.assign[:total] % n).view(batch, n)

    eps = torch.maximum(max_cost / 4.0, eps_final)
    while True:
        last_phase = bool((eps <= eps_final).all())
        run_phase(
            benefit_rows, dense_keys, eps, stop_at_tail=not last_phase, stall_rounds=max_rounds
        )
        if last_phase:
            break
        eps = torch.maximum(eps / scale_factor, eps_final)
        undo_violations(benefit_rows, dense_keys, eps)
    return (state.assign[:total] % n).view(batch, n)


class _AuctionState:
    """Flat auction bookkeeping: prices and owners per object key b*N + j, assignments per
    person key b*N + i (object keys), and a trash slot at index B*N for "no owner"."""

    def __init__(self, price, assign, owner, batch: int, n: int) -> None:
        self.price, self.assign, self.owner = price, assign, owner
        self.batch, self.n = batch, n
        total = batch * n
        self.neg_inf = torch.full((total,), float("-inf"), device=price.device)
        self.no_person = torch.full((total,), -1, dtype=torch.int64, device=price.device)


def _bid_round(
    state: _AuctionState,
    bidder: torch.Tensor,
    rows: torch.Tensor,
    keys: torch.Tensor | None,
    eps: torch.Tensor,
) -> None:
    """One Jacobi round: every bidder bids for its best object over ``rows`` (all N objects when
    ``keys`` is None, else the objects ``keys``); each object goes to its highest bidder."""
    n = state.n
    bidder_b = bidder // n
    if keys is None:
        values = rows[bidder] - state.price.view(state.batch, n)[bidder_b]  # (K, N)
        top = values.topk(2, dim=1)
        key = bidder_b * n + top.indices[:, 0]  # flat object keys
    else:
        bidder_keys = keys[bidder]  # (K, k)
        values = rows[bidder] - state.price[bidder_keys]
        top = values.topk(2, dim=1)
        key = bidder_keys.gather(1, top.indices[:, :1])[:, 0]
    bid = state.price[key] + (top.values[:, 0] - top.values[:, 1]) + eps[bidder_b]
    best_bid = state.neg_inf.scatter_reduce(0, key, bid, "amax", include_self=True)
    candidate = torch.where(bid == best_bid[key], bidder, -1)
    winner = state.no_person.scatter_reduce(0, key, candidate, "amax", include_self=True)
    won = (winner >= 0).nonzero().squeeze(1)
    state.assign[state.owner[won]] = -1  # evict previous owners (unowned: the trash slot)
    new_owner = winner[won]
    state.owner[won] = new_owner
    state.assign[new_owner] = won
    state.price[won] = best_bid[won]


def _gauss_seidel_bids(
    state: _AuctionState, rows: torch.Tensor, eps: torch.Tensor, bidders: torch.Tensor
) -> None:
    """Textbook auction, one bid at a time over full benefit ``rows`` (B*N, N), until every
    person is assigned. CPU only, in place, on numpy views that share memory with the torch
    tensors (no copies)."""
    n, trash = state.n, state.batch * state.n
    rows_np = rows.numpy()
    price_np, assign_np, owner_np = state.price.numpy(), state.assign.numpy(), state.owner.numpy()
    eps_np = eps.numpy()
    queue = bidders.tolist()
    while queue:
        person = queue.pop()
        b = person // n
        offset = b * n
        values = rows_np[person] - price_np[offset : offset + n]
        best = int(values.argmax())
        best_value = values[best]
        values[best] = -np.inf
        second_value = values.max()
        key = offset + best
        price_np[key] += best_value - second_value + eps_np[b]
        previous = int(owner_np[key])
        owner_np[key] = person
        assign_np[person] = key
        if previous != trash:
            assign_np[previous] = -1
            queue.append(previous)


def _auction_from_points(x: torch.Tensor, y: torch.Tensor, rel_tol: float) -> torch.Tensor:
    xs = x.detach().to(torch.float32)
    ys = y.detach().to(torch.float32)
    centroid = ys.mean(dim=1, keepdim=True)
    # Direct differences, not the matmul expansion: the expansion's rounding, under the sqrt,
    # would swamp the small distances of well-matched clouds.
    cost = torch.cdist(xs - centroid, ys - centroid, compute_mode="donot_use_mm_for_euclid_dist")
    return auction_assignment(cost, rel_tol=rel_tol)


def emd_assignment(
    x: torch.Tensor, y: torch.Tensor, method: str = "auction", rel_tol: float = 0.01
) -> torch.Tensor:
    """Assignment behind :func:`emd`: (B, N, 3), (B, N, 3) -> (B, N) int64 permutation.

    ``x[b, i]`` is matched with ``y[b, perm[b, i]]``. ``method="exact"`` is optimal;
    ``method="auction"`` is within ``rel_tol`` (relative, mean cost) of optimal.
    """
    _check(x, y, method)
    with torch.no_grad():
        if method == "exact":
            return _exact_assignment(x, y)
        return _auction_from_points(x, y, rel_tol)


def matched_distance(x: torch.Tensor, y: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance of the pairs (x_i, y_perm(i)): (B,) differentiable."""
    y_matched = torch.gather(y, 1, perm[..., None].expand(-1, -1, y.shape[-1]))
    return torch.sqrt(((x - y_matched) ** 2).sum(-1) + _SQRT_EPS).mean(dim=1)


def emd(
    x: torch.Tensor, y: torch.Tensor, method: str = "auction", rel_tol: float = 0.01
) -> torch.Tensor:
    """Earth mover's distance (mean Euclidean matched distance) per cloud pair.

    Args:
        x: (B, N, 3) float tensor.
        y: (B, N, 3) float tensor (same N: EMD is a one-to-one matching).
        method: ``"auction"`` (fast, training; within ``rel_tol`` of optimal) or ``"exact"``
            (scipy, CPU; the metric).
        rel_tol: auction's guaranteed relative error bound (ignored by ``"exact"``).

    Returns:
        (B,) EMD in input units, differentiable w.r.t. ``x`` and ``y`` through the matched pairs
        (the assignment itself is piecewise constant).
    """
    perm = emd_assignment(x, y, method=method, rel_tol=rel_tol)
    return matched_distance(x, y, perm)


def emd_naive(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Reference twin: minimum over all N! permutations (float64; N <= 8 only)."""
    _check(x, y, "exact")
    n = x.shape[1]
    if n > 8:
        raise ValueError(f"emd_naive enumerates N! permutations; N={n} > 8 is too many")
    perms = torch.tensor(list(itertools.permutations(range(n))), device=x.device)  # (N!, N)
    dist = torch.sqrt(((x[:, :, None, :] - y[:, None, :, :]) ** 2).sum(-1) + _SQRT_EPS)
    # totals[b, p] = sum_i dist[b, i, perms[p, i]]
    rows = torch.arange(n, device=x.device)
    totals = dist[:, rows[None, :], perms].sum(-1)  # (B, N!)
    return totals.min(dim=1).values / n
