"""Earth mover's distance between equal-size point clouds (optimal one-to-one matching).

Definition: for clouds x and y of N points each,

    EMD(x, y) = min over permutations p of  (1/N) sum_i |x_i - y_p(i)|

the **mean Euclidean** (not squared) distance of the optimal assignment, in input units.

Two ways to find the assignment (always under ``torch.no_grad``; the loss is then differentiated
through the matched pairs only, ``mean_i sqrt(|x_i - y_p(i)|^2 + 1e-12)``: the tiny constant keeps
the gradient finite where two points coincide and biases the value by at most 1e-6):

- ``method="exact"`` (:mod:`.exact`): ``scipy.optimize.linear_sum_assignment`` on the float64
  distance matrix; the reference and the metric (docs/training.md, "Losses").
- ``method="auction"``: Bertsekas' auction algorithm with epsilon scaling (see
  ``auction_assignment``). CPU tensors: a compiled sequential (Gauss-Seidel) auction per cloud
  (numba, :mod:`.numba_auction`), or, where numba does not import, the vectorised numpy auction
  (:mod:`.numpy_auction`); other devices: the device auction (:mod:`.torch_auction`), which
  ``cpu_path="torch"`` also runs on CPU tensors. Its result's mean cost is **guaranteed** at
  most ``rel_tol`` (default 1%) above the optimum, proved per cloud by the duality certificate
  (:mod:`.certificate`) or by the auction theorem (total cost within N * eps of optimal after a
  full-row phase at eps <= rel_tol x a lower bound / N), unless the clouds nearly coincide (eps
  is floored at 1e-5 x the largest distance), up to float32 rounding of the costs. Measured
  errors are well below the bound (docs/ops.md).

Modules: ``_common`` (checks, constants, thread pool), ``exact``, ``certificate``,
``numba_auction``, ``numpy_auction``, ``torch_auction``; this package holds the public entry
points. ``glissando.ops.emd`` (the attribute) is the function :func:`emd`.
"""

from __future__ import annotations

import itertools

import torch

from glissando.ops import compiled
from glissando.ops.emd._common import (
    _CPU_PATHS,
    _MAX_ROUNDS,
    _SCALE_FACTOR,
    _SQRT_EPS,
    _check,
)
from glissando.ops.emd.exact import _exact_assignment
from glissando.ops.emd.numba_auction import _auction_numba, _auction_numba_points
from glissando.ops.emd.numpy_auction import _auction_cpu
from glissando.ops.emd.torch_auction import _TAIL_FRACTION, _auction_torch

__all__ = [
    "emd",
    "emd_assignment",
    "emd_naive",
    "auction_assignment",
    "auction_cpu_path",
    "matched_distance",
]


def auction_cpu_path() -> str:
    """Which implementation ``method="auction"`` runs on CPU tensors: ``"numba"`` (compiled
    Gauss-Seidel auction) when numba imports, else ``"numpy"`` (vectorised auction)."""
    return "numba" if compiled.numba is not None else "numpy"


@torch.no_grad()
def auction_assignment(
    cost: torch.Tensor,
    rel_tol: float = 0.01,
    scale_factor: float = _SCALE_FACTOR,
    phase_tail_fraction: float | None = None,
    sequential_tail: int = 4,
    candidates: int = 32,
    max_rounds: int = _MAX_ROUNDS,
    cpu_path: str | None = None,
    stats: dict | None = None,
) -> torch.Tensor:
    """Near-optimal assignment of an equal-size cost matrix by the auction algorithm.

    Forward auction with epsilon scaling. The result's mean cost is **at most ``rel_tol``
    (relative) above the optimum**, proved for every cloud by one of:

    - a duality certificate (:mod:`glissando.ops.emd.certificate`): for any prices p,
      ``D = sum_i min_j (C_ij + p_j) - sum_j p_j`` (and its tightening ``sum_i u_i + sum_j
      min_i (C_ij - u_i)``) is a lower bound of the optimal total cost, so ``P - D <= rel_tol *
      D`` for the assignment's total P proves the bound whatever produced P (checked over all N
      objects in float64 sums);
    - the auction theorem: a phase whose every bid read full rows ends with eps-complementary
      slackness over all objects, hence ``P <= OPT + N * eps``; its eps is at most
      ``rel_tol * D_best / N`` with D_best the best lower bound so far (at least
      ``N * max(mean row min, mean column min)``).

    CPU tensors, ``cpu_path="numba"`` (the default when numba imports;
    :mod:`~glissando.ops.emd.numba_auction`): a compiled sequential (Gauss-Seidel) auction per
    cloud over full rows, float64 prices, the clouds on a thread pool; after each phase the
    certificate is evaluated, a proved cloud stops, otherwise only the persons violating eps-CS
    for the new eps are unassigned (prices kept).

    CPU tensors, ``cpu_path="numpy"`` (the fallback without numba;
    :mod:`~glissando.ops.emd.numpy_auction`, one torch thread): Jacobi rounds over each person's
    ``candidates`` cheapest objects while many persons bid, full rows for small rounds and
    stalled phases, at most ``sequential_tail`` bidders one at a time; the certificate after each
    phase; a failed target phase restarts eps-scaling on full rows from the largest eps-CS
    violation.

    Other devices, and CPU tensors with ``cpu_path="torch"``
    (:mod:`~glissando.ops.emd.torch_auction`, the device code on either): Jacobi rounds over
    full rows; intermediate phases end at ``phase_tail_fraction`` of the persons still bidding;
    the last phase (eps = rel_tol * D_best / N) stops early on the certificate of a completed
    assignment; one host synchronisation per bidding round.

    Args:
        cost: (B, N, N) float tensor, cost[b, i, j] >= 0 of matching person i with object j
            (finite; read as float32).
        rel_tol: guaranteed relative excess of the mean cost over the optimum.
        scale_factor: epsilon divisor between phases.
        phase_tail_fraction: fraction of the persons still bidding at which an intermediate
            phase of the device auction ends (None: ``torch_auction._TAIL_FRACTION``, 0.1).
        sequential_tail: bidder count at or below which numpy CPU runs bid one at a time.
        candidates: candidate-list length k of the numpy CPU path (0, 1 or >= N: full rows
            only); the compiled and device paths always read full rows.
        max_rounds: safety limit (RuntimeError when exceeded) on vectorised bidding rounds, and
            on ``max_rounds * N`` single bids per cloud in the compiled path.
        cpu_path: ``"numba"``, ``"numpy"`` or ``"torch"`` (the device auction) for CPU tensors;
            None: :func:`auction_cpu_path`. Ignored for other devices.
        stats: optional dict; the device auction writes ``rounds``, ``phases``, ``checks`` and
            ``syncs`` (host reads of device values) into it.

    Returns:
        (B, N) int64 permutation: person i gets object ``perm[b, i]``.
    """
    if cost.ndim != 3 or cost.shape[1] != cost.shape[2]:
        raise ValueError(f"cost must have shape (B, N, N), got {tuple(cost.shape)}")
    if not scale_factor > 1.0:
        raise ValueError(f"scale_factor must be > 1 (eps shrinks by it), got {scale_factor}")
    if phase_tail_fraction is None:
        phase_tail_fraction = _TAIL_FRACTION
    if not 0.0 <= phase_tail_fraction < 1.0:
        raise ValueError(f"phase_tail_fraction must be in [0, 1), got {phase_tail_fraction}")
    if cpu_path is None:
        cpu_path = auction_cpu_path()
    if cpu_path not in _CPU_PATHS:
        raise ValueError(f"cpu_path must be one of {_CPU_PATHS}, got {cpu_path!r}")
    if cost.shape[0] == 0:
        return torch.zeros((0, cost.shape[1]), dtype=torch.int64, device=cost.device)
    if cost.device.type != "cpu":
        return _auction_torch(
            cost, rel_tol, scale_factor, max_rounds, phase_tail_fraction, stats=stats
        )
    if cpu_path == "torch":
        # The device code on CPU tensors, on one torch thread (as the numpy path below: its
        # rounds are small ops; measured on the price-war case at load 9 on 2 cores: 5.2 s with
        # 1 thread against 15.3 s with 2).
        return _on_one_thread(
            _auction_torch, cost, rel_tol, scale_factor, max_rounds, phase_tail_fraction, stats
        )
    if cpu_path == "numba":
        if compiled.numba is None:
            raise ValueError('cpu_path="numba" needs numba, which does not import here')
        perm = _auction_numba(
            cost.detach().to(torch.float32).contiguous().numpy(), rel_tol, scale_factor, max_rounds
        )
        return torch.from_numpy(perm)
    # Thousands of tiny ops: OpenMP fork/join would dominate them, and on a loaded machine a
    # descheduled worker thread stalls every op (measured: 20x slower with 2 threads than with 1
    # on the shared 2-core machine). The few large ops lose little.
    return _on_one_thread(
        _auction_cpu, cost, rel_tol, scale_factor, sequential_tail, candidates, max_rounds
    )


def _on_one_thread(function, *args):
    """``function(*args)`` with one torch thread, the previous count restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return function(*args)
    finally:
        torch.set_num_threads(threads)


def _auction_from_points(
    x: torch.Tensor, y: torch.Tensor, rel_tol: float, cpu_path: str | None
) -> torch.Tensor:
    if cpu_path is None:
        cpu_path = auction_cpu_path()
    if x.device.type == "cpu" and cpu_path == "numba":
        if compiled.numba is None:
            raise ValueError('cpu_path="numba" needs numba, which does not import here')
        return torch.from_numpy(_auction_numba_points(x, y, rel_tol))
    xs = x.detach().to(torch.float32)
    ys = y.detach().to(torch.float32)
    centroid = ys.mean(dim=1, keepdim=True)
    # Direct differences, not the matmul expansion: the expansion's rounding, under the sqrt,
    # would swamp the small distances of well-matched clouds.
    cost = torch.cdist(xs - centroid, ys - centroid, compute_mode="donot_use_mm_for_euclid_dist")
    return auction_assignment(cost, rel_tol=rel_tol, cpu_path=cpu_path)


def emd_assignment(
    x: torch.Tensor,
    y: torch.Tensor,
    method: str = "auction",
    rel_tol: float = 0.01,
    cpu_path: str | None = None,
) -> torch.Tensor:
    """Assignment behind :func:`emd`: (B, N, 3), (B, N, 3) -> (B, N) int64 permutation.

    ``x[b, i]`` is matched with ``y[b, perm[b, i]]``. ``method="exact"`` is optimal;
    ``method="auction"`` is within ``rel_tol`` (relative, mean cost) of optimal; ``cpu_path``
    picks its CPU implementation (:func:`auction_assignment`; ``"torch"``: the GPU code).
    """
    _check(x, y, method)
    if cpu_path is not None and cpu_path not in _CPU_PATHS:
        raise ValueError(f"cpu_path must be one of {_CPU_PATHS} or None, got {cpu_path!r}")
    with torch.no_grad():
        if method == "exact":
            return _exact_assignment(x, y)
        return _auction_from_points(x, y, rel_tol, cpu_path)


def matched_distance(x: torch.Tensor, y: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance of the pairs (x_i, y_perm(i)): (B,) differentiable."""
    y_matched = torch.gather(y, 1, perm[..., None].expand(-1, -1, y.shape[-1]))
    return torch.sqrt(((x - y_matched) ** 2).sum(-1) + _SQRT_EPS).mean(dim=1)


def emd(
    x: torch.Tensor,
    y: torch.Tensor,
    method: str = "auction",
    rel_tol: float = 0.01,
    cpu_path: str | None = None,
) -> torch.Tensor:
    """Earth mover's distance (mean Euclidean matched distance) per cloud pair.

    Args:
        x: (B, N, 3) float tensor.
        y: (B, N, 3) float tensor (same N: EMD is a one-to-one matching).
        method: ``"auction"`` (fast, training; within ``rel_tol`` of optimal) or ``"exact"``
            (scipy, CPU; the metric).
        rel_tol: auction's guaranteed relative error bound (ignored by ``"exact"``).
        cpu_path: the auction's implementation for CPU tensors: ``"numba"``, ``"numpy"`` or
            ``"torch"`` (the code GPU tensors run); None: :func:`auction_cpu_path`. Ignored by
            ``"exact"`` and for other devices.

    Returns:
        (B,) EMD in input units, differentiable w.r.t. ``x`` and ``y`` through the matched pairs
        (the assignment itself is piecewise constant).
    """
    perm = emd_assignment(x, y, method=method, rel_tol=rel_tol, cpu_path=cpu_path)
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
