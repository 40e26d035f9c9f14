"""Device auction (``_auction_torch``): the vectorised torch auction GPU tensors run (and CPU
tensors with ``cpu_path="torch"``), bounded work, the same proved bound as the CPU paths.

Jacobi rounds: every unassigned person of an unfinished cloud bids at once over its **full row**
(reduced cost ``C[i, j] + p[j]``), raising its best object's price by (second best - best) +
eps; each object goes to its highest bidder. One host synchronisation per round (the bidder
list), the rest of a round is sync-free. Schedule (docs/ops.md, "Device auction"):

- eps starts at max cost / 4 and is divided by ``scale_factor`` per phase, landing on the
  guaranteed ``eps_min = rel_tol * D_best / N`` (D_best the best duality bound so far,
  :mod:`certificate`) instead of a phase just above it;
- an intermediate phase ends once at most ``tail_fraction`` of the batch's persons still bid
  (its leftovers bid on in the next phase, prices kept): the long eviction chains of a phase's
  end are the Jacobi auction's price war, and only the last phase needs them resolved;
- in the last phase, once at most ``_CHECK_FRACTION`` of the persons bid, every
  ``_CHECK_EVERY`` rounds the leftovers are matched to the free objects
  (:func:`_complete`, no bidding, no price change) and the completed permutation is kept for
  every cloud whose duality certificate ``P - D_best <= rel_tol * D_best`` it passes;
- after every phase: the certificate; a cloud stops when proved, or after its last phase (all
  bids read full rows at eps <= eps_min, so ``P <= OPT + N eps <= (1 + rel_tol) OPT``, the
  auction theorem); otherwise only the persons violating eps-CS for the new eps are unassigned.
"""

from __future__ import annotations

import torch

from glissando.ops.emd._common import _EPS_FLOOR, _START_DIVISOR, _TARGET_FACTOR
from glissando.ops.emd.certificate import dual_bound

# An intermediate phase ends when at most this fraction of the unfinished clouds' persons bid.
# Measured on the price-war case (N=2048, B=2, rel_tol 0.01): 0.1 -> 118-145 rounds, 0.05 ->
# 134-189, 0.01 -> 241-294 (and 7,811 rounds when every phase ran to its end).
_TAIL_FRACTION = 0.1
# Last phase's tail: once at most this fraction of the persons bid, bidding runs _HOPS rounds
# per host synchronisation, and the certificate is attempted after _CHECK_EVERY rounds, then
# at doubling intervals (each attempt reads the costs twice, like ~2 full bidding rounds).
_CHECK_FRACTION = 0.05
_CHECK_EVERY = 16
# Rounds per host synchronisation in the last phase's tail (counted as rounds even where the
# phase ended during them).
_HOPS = 16


# Proposal rounds of the completion before the remaining leftovers are paired in index order.
_COMPLETION_ROUNDS = 8


class _State:
    """Flat auction bookkeeping over the batch: object and person keys b*N + j, b*N + i. Slot
    B*N of ``price``, ``assign`` and ``owner`` is a trash slot that absorbs the writes for
    "nobody" (reset after each round), so that rounds need no data-dependent shapes."""

    def __init__(self, batch: int, n: int, device: torch.device) -> None:
        self.batch, self.n, self.total = batch, n, batch * n
        self.price_slots = torch.zeros(self.total + 1, dtype=torch.float32, device=device)
        self.price = self.price_slots[: self.total]  # a view: (B*N,) object prices
        self.assign = torch.full((self.total + 1,), -1, dtype=torch.int64, device=device)
        self.owner = torch.full((self.total + 1,), self.total, dtype=torch.int64, device=device)
        self.keys = torch.arange(self.total, device=device)
        self.base = (torch.arange(batch, device=device) * n).repeat_interleave(n)
        self.no_bid = torch.full((self.total + 1,), float("-inf"), device=device)
        self.no_slot = torch.full((self.total + 1,), -1, dtype=torch.int64, device=device)


def _bid_round(
    state: _State, rows: torch.Tensor, slots: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """One Jacobi round over full rows (``rows``: (B*N, N) costs), in place, no host read.

    ``slots`` (K,) holds the bidders' person keys, -1 for an empty slot. Every bidder bids for
    its cheapest object under reduced costs ``C + p``, raising its price by (second cheapest -
    cheapest) + eps; each object goes to its highest bidder (ties: the highest slot). Returns
    the slots after the round: a loser keeps its slot, a winner's slot takes the person it
    evicted (-1 where the object was free). So the bidders of the next round are exactly the
    unassigned persons again, in a buffer of fixed size (rounds can follow each other without a
    host read: the tail of the last phase runs ``_HOPS`` of them per synchronisation)."""
    n, trash = state.n, state.total
    valid = slots >= 0
    person = slots.clamp(min=0)
    person_b = person // n
    reduced = rows[person] + state.price.view(state.batch, n)[person_b]  # (K, N)
    low = reduced.topk(2, dim=1, largest=False)
    key = torch.where(valid, person_b * n + low.indices[:, 0], trash)
    increment = (low.values[:, 1] - low.values[:, 0]) + eps[person_b]
    bid = torch.where(valid, state.price_slots[key] + increment, float("-inf"))
    best_bid = state.no_bid.scatter_reduce(0, key, bid, "amax", include_self=True)
    slot = torch.arange(slots.numel(), device=slots.device)
    candidate = torch.where(valid & (bid == best_bid[key]), slot, -1)
    winner = state.no_slot.scatter_reduce(0, key, candidate, "amax", include_self=True)
    won = valid & (winner[key] == slot)
    target = torch.where(won, key, trash)
    previous = torch.where(won, state.owner[target], trash)
    state.assign.scatter_(0, previous, -1)  # evict the previous owners
    state.owner.scatter_(0, target, person)
    state.assign.scatter_(0, torch.where(won, person, trash), key)
    state.price_slots.scatter_(0, target, bid)
    state.owner[trash] = trash
    state.assign[trash] = -1
    state.price_slots[trash] = 0.0
    return torch.where(won, torch.where(previous == trash, -1, previous), slots)


def _complete(state: _State, rows: torch.Tensor, left: torch.Tensor, active: torch.Tensor):
    """A permutation from the partial assignment: the unassigned persons ``left`` (flat keys,
    sorted) of the clouds ``active`` (per object key) take free objects of their cloud.

    ``_COMPLETION_ROUNDS`` proposal rounds on the (K, K) reduced costs (each unmatched person
    proposes to its cheapest free object, each object keeps its cheapest proposer), then the
    rest are paired in index order (per cloud both lists have the same length). No bidding and
    no price change; quality only matters to the certificate. Returns (B*N,) object keys."""
    assign = state.assign[: state.total].clone()
    k = left.numel()
    free_mask = (state.owner[: state.total] == state.total) & active
    free = torch.sort(free_mask.to(torch.int8), descending=True, stable=True).indices[:k]
    n = state.n
    sub = rows[left][:, free % n] + state.price[free][None, :]
    sub = sub.masked_fill((left // n)[:, None] != (free // n)[None, :], float("inf"))
    slots = torch.arange(k, device=left.device)
    match = torch.full((k + 1,), -1, dtype=torch.int64, device=left.device)
    taken = torch.zeros(k, dtype=torch.bool, device=left.device)
    inf = torch.full((k,), float("inf"), device=left.device)
    for _ in range(_COMPLETION_ROUNDS):
        open_cost = sub.masked_fill(taken[None, :] | (match[:k] >= 0)[:, None], float("inf"))
        value, target = open_cost.min(dim=1)
        proposing = torch.isfinite(value)
        lowest = inf.scatter_reduce(0, target, torch.where(proposing, value, inf), "amin")
        proposal = torch.where(proposing & (value == lowest[target]), slots, k)
        winner = torch.full((k,), k, dtype=torch.int64, device=left.device).scatter_reduce(
            0, target, proposal, "amin"
        )
        accepted = winner < k
        match.scatter_(0, torch.where(accepted, winner, k), slots)
        taken |= accepted
    match = match[:k]
    unmatched = torch.sort((match < 0).to(torch.int8), descending=True, stable=True).indices
    untaken = torch.sort((~taken).to(torch.int8), descending=True, stable=True).indices
    rest = torch.empty_like(match).scatter_(0, unmatched, untaken)
    assign[left] = free[torch.where(match >= 0, match, rest)]
    return assign


@torch.no_grad()
def _auction_torch(
    cost: torch.Tensor,
    rel_tol: float,
    scale_factor: float,
    max_rounds: int,
    tail_fraction: float = _TAIL_FRACTION,
    stats: dict | None = None,
) -> torch.Tensor:
    """Device auction of (B, N, N) costs -> (B, N) int64 permutation (see the module docstring).

    ``stats``, if given, receives ``rounds`` (bidding rounds), ``phases``, ``checks``
    (certificate attempts inside last phases) and ``syncs`` (host reads of device values)."""
    batch, n, _ = cost.shape
    device = cost.device
    counts = {"rounds": 0, "phases": 0, "checks": 0, "syncs": 0}
    if stats is not None:
        stats.update(counts)
    if n == 1 or batch == 0:
        return torch.zeros((batch, n), dtype=torch.int64, device=device)
    cost = cost.detach().to(torch.float32).contiguous()
    rows = cost.view(batch * n, n)
    state = _State(batch, n, device)
    total = state.total
    max_cost = cost.amax(dim=(1, 2)).double()
    dual_best = n * torch.maximum(
        cost.amin(dim=2).double().mean(dim=1), cost.amin(dim=1).double().mean(dim=1)
    )
    # 1e-30: all-zero costs, where eps 0 would bid forever.
    floor = torch.clamp(_EPS_FLOOR * max_cost, min=1e-30)
    eps = torch.maximum(max_cost / _START_DIVISOR, floor)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    result = torch.zeros(total, dtype=torch.int64, device=device)

    def certified(assign: torch.Tensor, price: torch.Tensor):
        """(B,) primal <= (1 + rel_tol) D_best for the permutation ``assign`` (object keys),
        the new D_best, each person's best reduced cost and own cost (B*N,). Unassigned persons
        (finished or incomplete clouds, whose verdict is not used) stand in with their own
        index."""
        assign = torch.where(assign >= 0, assign, state.keys)
        own = rows.gather(1, (assign - state.base)[:, None])[:, 0]
        primal = own.view(batch, n).double().sum(dim=1)
        best, dual = dual_bound(cost, price.view(batch, n))
        bound = torch.maximum(dual_best, dual)
        return primal - bound <= rel_tol * bound, bound, best.view(-1), own

    while True:
        counts["phases"] += 1
        eps_min = torch.maximum(rel_tol * dual_best / n, floor)
        guaranteed = eps <= eps_min * (1 + 1e-6)  # the auction theorem applies at its end
        last = eps <= _TARGET_FACTOR * eps_min * (1 + 1e-6)  # no tail stop
        active = (~done).repeat_interleave(n)
        flags = torch.stack([(last & ~done).any(), (~done).sum()]).tolist()
        counts["syncs"] += 1
        any_last, active_clouds = bool(flags[0]), int(flags[1])
        eps32 = eps.float()
        next_check = None  # last phase: round count of the next certificate attempt
        interval = _CHECK_EVERY
        phase_rounds = 0
        finished_all = False
        while True:
            bidder = ((state.assign[:total] < 0) & active).nonzero().squeeze(1)
            counts["syncs"] += 1
            count = bidder.numel()
            if count == 0:
                break
            if not any_last and count <= tail_fraction * n * active_clouds:
                break
            tail = any_last and count <= _CHECK_FRACTION * n * active_clouds
            if tail and (next_check is None or phase_rounds >= next_check):
                next_check, interval = phase_rounds + interval, 2 * interval
                counts["checks"] += 1
                completed = _complete(state, rows, bidder, active)
                ok, _, _, _ = certified(completed, state.price)
                ok &= ~done
                result = torch.where(ok.repeat_interleave(n), completed, result)
                done |= ok
                active = (~done).repeat_interleave(n)
                left = int((~done).sum())
                counts["syncs"] += 1
                if left == 0:
                    finished_all = True
                    break
                if left < active_clouds:
                    active_clouds = left
                    continue  # the certified clouds' persons leave the bidder list
            hops = _HOPS if tail else 1
            counts["rounds"] += hops
            phase_rounds += hops
            if counts["rounds"] > max_rounds:
                raise RuntimeError(f"auction did not converge in {max_rounds} rounds")
            slots = bidder
            for _ in range(hops):
                slots = _bid_round(state, rows, slots, eps32)
        if finished_all:
            break
        # Phase end: the active clouds' persons are assigned, except after a tail stop. The
        # prices' dual bound holds either way; the primal only counts for complete clouds.
        owned = state.assign[:total]
        assigned = (owned >= 0).view(batch, n).all(dim=1)
        ok, dual_best, best, own = certified(owned, state.price)
        finished = ~done & assigned & (ok | guaranteed)
        result = torch.where(finished.repeat_interleave(n), state.assign[:total], result)
        done |= finished
        counts["syncs"] += 1
        if bool(done.all()):
            break
        eps_min = torch.maximum(rel_tol * dual_best / n, floor)
        new_eps = eps / scale_factor
        target = _TARGET_FACTOR * eps_min
        new_eps = torch.where(new_eps < 3.0 * target, target, new_eps)
        new_eps = torch.where(last, eps_min, new_eps)  # the target phase was not certified
        eps = torch.where(done, eps, torch.maximum(new_eps, eps_min))
        # Keep only the assignments that satisfy eps-CS for the new eps (prices kept).
        own_reduced = own + state.price[owned.clamp(min=0)]
        undo = (owned >= 0) & (own_reduced > best + eps.float().repeat_interleave(n)) & active
        state.owner.scatter_(0, torch.where(undo, owned, total), total)
        state.assign[:total] = torch.where(undo, -1, owned)
    if stats is not None:
        stats.update(counts)
    return (result - state.base).view(batch, n)
