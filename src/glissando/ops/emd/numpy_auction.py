"""Vectorised numpy auction (``cpu_path="numpy"``, the CPU fallback where numba does not import):
Jacobi rounds over candidate lists and full rows, a Gauss-Seidel tail, the duality certificate
after every phase; see ``auction_assignment`` and docs/ops.md."""

from __future__ import annotations

import numpy as np
import torch

from glissando.ops.emd._common import _EPS_FLOOR, _START_DIVISOR, _TARGET_FACTOR
from glissando.ops.emd.certificate import tightened_dual

# Candidate-stage rounds without a new minimum of unassigned persons before handing over to the
# full-row stage (normal phases set a new minimum every few rounds).
_STALL_ROUNDS = 50
# Vectorised rounds reading at most this many cost entries use full rows (cheap and exact).
_DENSE_ENTRIES = 1 << 16


@torch.no_grad()
def _auction_cpu(
    cost: torch.Tensor,
    rel_tol: float,
    scale_factor: float,
    sequential_tail: int,
    candidates: int,
    max_rounds: int,
) -> torch.Tensor:
    """CPU auction on numpy arrays (see ``auction_assignment``). Returns (B, N) int64."""
    batch, n, _ = cost.shape
    if n == 1:
        return torch.zeros((batch, 1), dtype=torch.int64)
    cost = cost.detach().to(torch.float32).contiguous()
    auction = _NumpyAuction(cost.numpy(), candidates, sequential_tail, max_rounds)
    cost_np = auction.cost
    max_cost = cost_np.reshape(batch, -1).max(axis=1).astype(np.float64)
    # Totals (sum over persons) of lower bounds of the optimal cost.
    mean_row_min = cost_np.min(axis=2).mean(axis=1, dtype=np.float64)
    mean_col_min = cost_np.min(axis=1).mean(axis=1, dtype=np.float64)
    dual_best = n * np.maximum(mean_row_min, mean_col_min)
    # Keeps float32 prices meaningful (nearly coincident clouds); 1e-30: all-zero costs, where
    # eps 0 would bid forever.
    cost_floor = np.maximum(_EPS_FLOOR * max_cost, 1e-30)
    eps = np.maximum(max_cost / _START_DIVISOR, cost_floor)
    done = np.zeros(batch, dtype=bool)
    dense_phase = not auction.use_candidates
    full_rows_only = not auction.use_candidates
    while True:
        exact = auction.run_phase(eps, dense_phase)
        own_cost, row_best = auction.phase_end(cost, done)
        primal = own_cost.sum(axis=1, dtype=np.float64)
        price = auction.price.reshape(batch, n)
        dual = row_best.sum(axis=1, dtype=np.float64) - price.sum(axis=1, dtype=np.float64)
        dual[done] = -np.inf  # finished clouds: row_best was not computed
        # The column pass tightens the dual (~2x smaller gap); only worth it near the end.
        near = ~done & (n * eps <= 6.0 * rel_tol * np.maximum(dual_best, dual))
        for b in np.flatnonzero(near):
            tight = tightened_dual(cost[b : b + 1], torch.from_numpy(row_best[b : b + 1]))
            dual[b] = max(dual[b], float(tight[0]))
        dual_best = np.maximum(dual_best, dual)
        eps_min = np.maximum(rel_tol * dual_best / n, cost_floor)
        at_floor = eps <= eps_min * (1 + 1e-6)
        certified = primal - dual_best <= rel_tol * dual_best
        done |= certified | (at_floor & exact)
        if done.all():
            break
        target = _TARGET_FACTOR * eps_min
        failed = ~done & (eps <= target * (1 + 1e-6))
        new_eps = eps / scale_factor
        # Land on the target instead of a phase just above it.
        new_eps = np.where(new_eps < 3.0 * target, target, new_eps)
        if failed.any() and not full_rows_only:
            # The candidate lists misled the phases (e.g. nearly 1-D clouds, whose nearest
            # objects all lie on one side): a full-row phase at the floor would have to repair
            # violations far larger than its eps (a price war). Scale again, on full rows only,
            # from the largest violation of complementary slackness.
            full_rows_only = True
            slack = own_cost + auction.price[auction.assign].reshape(batch, n) - row_best
            new_eps = np.where(failed, slack.max(axis=1).astype(np.float64), new_eps)
        elif failed.any():
            new_eps = np.where(failed, eps_min, new_eps)  # failed target on full rows: floor
        eps = np.where(done, eps, np.maximum(new_eps, eps_min))
        dense_phase = full_rows_only or bool((eps <= eps_min * (1 + 1e-6))[~done].all())
        auction.undo_violations(row_best, eps, done)
    return torch.from_numpy(auction.permutation())


class _NumpyAuction:
    """Forward auction state on numpy arrays, flat over the batch: person key b*N + i, object
    key b*N + j. ``price[object]``, ``assign[person]`` (object key or -1), ``owner[object]``
    (person key or -1). Reduced cost of a bid: cost + price (a person takes the cheapest)."""

    def __init__(self, cost: np.ndarray, candidates: int, sequential_tail: int, max_rounds: int):
        batch, n, _ = cost.shape
        self.cost, self.batch, self.n = cost, batch, n
        self.total = total = batch * n
        self.rows = cost.reshape(total, n)
        self.base = np.repeat(np.arange(batch, dtype=np.int64) * n, n)
        self.price = np.zeros(total, dtype=np.float32)
        self.assign = np.full(total, -1, dtype=np.int64)
        self.owner = np.full(total, -1, dtype=np.int64)
        self.best_bid = np.full(total, -np.inf, dtype=np.float32)  # scratch, reset after use
        self.slot = np.full(total, -1, dtype=np.int64)  # scratch, reset after use
        self.arange = np.arange(total)
        self.sequential_tail = sequential_tail
        self.max_rounds, self.rounds = max_rounds, 0
        self.use_candidates = 2 <= candidates < n
        if self.use_candidates:
            cand = np.argpartition(self.rows, candidates - 1, axis=1)[:, :candidates]
            self.cand_cost = np.take_along_axis(self.rows, cand, axis=1)
            self.cand_keys = cand + self.base[:, None]

    def permutation(self) -> np.ndarray:
        return (self.assign - self.base).reshape(self.batch, self.n)

    def run_phase(self, eps: np.ndarray, dense: bool) -> bool:
        """Bid until every person is assigned. Returns whether every bid read full rows (then
        eps-CS holds over all objects: the auction's N * eps bound applies)."""
        eps_person = np.repeat(eps.astype(np.float32), self.n)
        bidders = np.flatnonzero(self.assign < 0)
        exact = True
        fewest, since_fewest = bidders.size + 1, 0
        while bidders.size:
            count = bidders.size
            if count <= self.sequential_tail:
                self.gauss_seidel(bidders.tolist(), eps)
                break
            if count < fewest:
                fewest, since_fewest = count, 0
            else:
                since_fewest += 1
            self.rounds += 1
            if self.rounds > self.max_rounds:
                raise RuntimeError(f"auction did not converge in {self.max_rounds} rounds")
            # Few bidders: full rows cost little. Candidate lists stalled (persons whose lists
            # cover fewer objects than persons): full rows for the rest of the phase.
            full = dense or count * self.n <= _DENSE_ENTRIES or since_fewest > _STALL_ROUNDS
            exact &= full
            bidders = self.bid_round(bidders, eps_person, full)
        return exact

    def bid_round(self, bidders: np.ndarray, eps_person: np.ndarray, full: bool) -> np.ndarray:
        """One Jacobi round; returns the unassigned persons afterwards."""
        k = self.arange[: bidders.size]
        if full:
            reduced = self.rows[bidders] + self.price.reshape(self.batch, self.n)[bidders // self.n]
            best = reduced.argmin(axis=1)
            key = best + self.base[bidders]
        else:
            keys = self.cand_keys[bidders]
            reduced = self.cand_cost[bidders] + self.price[keys]
            best = reduced.argmin(axis=1)
            key = keys[k, best]
        first = reduced[k, best]
        reduced[k, best] = np.inf
        second = np.minimum.reduce(reduced, axis=1)
        bid = self.price[key] + (second - first) + eps_person[bidders]
        sorted_key = np.sort(key)
        if not (sorted_key[1:] == sorted_key[:-1]).any():
            # No two bids for one object (most tail rounds): every bidder wins.
            evicted = self.owner[key]
            self.owner[key] = bidders
            self.assign[bidders] = key
            self.price[key] = bid
            evicted = evicted[evicted >= 0]
            self.assign[evicted] = -1
            return evicted
        # Highest bid per object wins; among equal bids, whichever write lands in slot.
        best_bid, slot = self.best_bid, self.slot
        np.maximum.at(best_bid, key, bid)
        top = bid == best_bid[key]
        slot[key[top]] = k[top]
        won = slot[key] == k
        best_bid[key] = -np.inf
        slot[key] = -1
        won_key, winner = key[won], bidders[won]
        evicted = self.owner[won_key]
        self.owner[won_key] = winner
        self.assign[winner] = won_key
        self.price[won_key] = bid[won]
        evicted = evicted[evicted >= 0]
        self.assign[evicted] = -1
        return np.concatenate([bidders[~won], evicted])

    def gauss_seidel(self, queue: list, eps: np.ndarray) -> None:
        """Textbook auction, one bid at a time over full rows, until every person is assigned."""
        n, rows, price, owner, assign = self.n, self.rows, self.price, self.owner, self.assign
        inf = np.float32(np.inf)
        while queue:
            person = queue.pop()
            b = person // n
            offset = b * n
            reduced = rows[person] + price[offset : offset + n]
            best = int(reduced.argmin())
            first = reduced[best]
            reduced[best] = inf
            key = offset + best
            price[key] += reduced.min() - first + eps[b]
            previous = int(owner[key])
            owner[key] = person
            assign[person] = key
            if previous >= 0:
                assign[previous] = -1
                queue.append(previous)

    def phase_end(self, cost: torch.Tensor, done: np.ndarray):
        """(B, N) cost of each person's object and (B, N) min_j (cost + price) over all objects
        (torch reductions, one cloud at a time to bound the temporary memory)."""
        batch, n = self.batch, self.n
        own = self.rows[self.arange, self.assign - self.base].reshape(batch, n)
        price = torch.from_numpy(self.price).view(batch, n)
        row_best = np.empty((batch, n), dtype=np.float32)
        for b in range(batch):
            if not done[b]:
                row_best[b] = (cost[b] + price[b]).amin(dim=1).numpy()
        row_best[done] = 0.0
        return own, row_best

    def undo_violations(self, row_best: np.ndarray, eps: np.ndarray, done: np.ndarray) -> None:
        """Unassign persons of unfinished clouds violating eps-CS (over all objects)."""
        own = self.rows[self.arange, self.assign - self.base] + self.price[self.assign]
        limit = row_best.reshape(-1) + np.repeat(eps.astype(np.float32), self.n)
        persons = np.flatnonzero((own > limit) & np.repeat(~done, self.n))
        self.owner[self.assign[persons]] = -1
        self.assign[persons] = -1
