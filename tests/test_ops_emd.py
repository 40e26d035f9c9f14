"""Earth mover's distance: exact against brute force, auction against exact."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from glissando.ops import auction_assignment, emd, emd_assignment, emd_naive, matched_distance
from glissando.ops.emd import auction_cpu_path

_spec = importlib.util.spec_from_file_location(
    "bench_ops", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ops.py"
)
bench_ops = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_ops)
price_war_clouds = bench_ops.price_war_clouds  # the benchmark's price-war case
emd_module = importlib.import_module("glissando.ops.emd")  # the package attribute is the function
numba_module = importlib.import_module("glissando.ops.emd.numba_auction")
numpy_module = importlib.import_module("glissando.ops.emd.numpy_auction")
torch_module = importlib.import_module("glissando.ops.emd.torch_auction")
# "torch": the vectorised torch auction that GPU tensors run, on CPU tensors.
CPU_PATHS = ("numba", "numpy", "torch")


def _pair(seed: int, batch: int, n: int, dtype=torch.float64, shape_like: bool = False):
    g = torch.Generator().manual_seed(seed)
    if shape_like:
        # Two samplings of the same sphere, one jittered: what a trained decoder's output and its
        # ground truth look like (small, structured distances).
        def sphere():
            v = torch.randn(batch, n, 3, generator=g, dtype=torch.float64)
            return 0.5 * v / v.norm(dim=-1, keepdim=True)

        x = sphere()
        y = sphere() + 0.01 * torch.randn(batch, n, 3, generator=g, dtype=torch.float64)
    else:
        x = torch.rand(batch, n, 3, generator=g, dtype=torch.float64)
        y = torch.rand(batch, n, 3, generator=g, dtype=torch.float64)
    return x.to(dtype), y.to(dtype)


def _is_permutation(perm: torch.Tensor) -> bool:
    n = perm.shape[-1]
    return bool((perm.sort(dim=-1).values == torch.arange(n)).all())


@pytest.mark.parametrize("batch,n", [(1, 1), (1, 2), (2, 4), (3, 6)])
def test_exact_matches_brute_force_values_and_gradients(batch, n):
    for seed in range(5):
        x, y = _pair(seed, batch, n)
        x_fast, y_fast = x.clone().requires_grad_(), y.clone().requires_grad_()
        x_ref, y_ref = x.clone().requires_grad_(), y.clone().requires_grad_()
        fast = emd(x_fast, y_fast, method="exact")
        ref = emd_naive(x_ref, y_ref)
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
        weights = torch.arange(1.0, batch + 1, dtype=torch.float64)
        grads_fast = torch.autograd.grad((fast * weights).sum(), (x_fast, y_fast))
        grads_ref = torch.autograd.grad((ref * weights).sum(), (x_ref, y_ref))
        for a, b in zip(grads_fast, grads_ref):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def test_auction_matches_brute_force_on_tiny_clouds():
    # Auction's bound (1% of the mean cost) is loose for N <= 6: check the permutation property
    # and the bound itself against the brute-force optimum.
    for seed in range(10):
        x, y = _pair(seed, 2, 6)
        perm = emd_assignment(x, y, method="auction")
        assert _is_permutation(perm)
        optimum = emd_naive(x, y)
        assert bool((matched_distance(x, y, perm) <= optimum * 1.01 + 1e-6).all())


@pytest.mark.parametrize("n", [32, 128, 400])
@pytest.mark.parametrize("shape_like", [False, True])
@pytest.mark.parametrize("candidates", [0, 8, 32])
def test_auction_within_stated_tolerance_of_exact(n, shape_like, candidates):
    x, y = _pair(n, 2, n, torch.float32, shape_like=shape_like)
    centroid = y.mean(dim=1, keepdim=True)
    cost = torch.cdist(x - centroid, y - centroid, compute_mode="donot_use_mm_for_euclid_dist")
    # Candidate lists are the numpy path's (the compiled path reads full rows).
    perm = auction_assignment(cost, rel_tol=0.01, candidates=candidates, cpu_path="numpy")
    assert perm.shape == (2, n) and perm.dtype == torch.int64
    assert _is_permutation(perm)
    exact = emd(x.double(), y.double(), method="exact")
    approx = matched_distance(x.double(), y.double(), perm)
    relative_error = (approx - exact) / exact
    # An assignment can only be as good as the optimum (up to float rounding) ...
    assert bool((relative_error > -1e-9).all())
    # ... and the auction's eps_final guarantees at most rel_tol above it.
    assert bool((relative_error < 0.01).all()), relative_error


def test_emd_auction_default_path_within_tolerance():
    x, y = _pair(11, 3, 300, torch.float32, shape_like=True)
    approx = emd(x.double(), y.double(), method="auction")
    exact = emd(x.double(), y.double(), method="exact")
    assert bool((approx >= exact - 1e-9).all()) and bool((approx <= exact * 1.01).all())


def test_auction_recovers_a_shuffle_exactly():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 300, 3, generator=g)
    shuffle = torch.stack([torch.randperm(300, generator=g) for _ in range(2)])
    y = torch.gather(x, 1, shuffle[..., None].expand(-1, -1, 3))
    perm = emd_assignment(x, y, method="auction")
    # x[i] == y[j] exactly when shuffle[j] == i: the optimum (cost 0) is the inverse shuffle.
    assert torch.equal(perm, shuffle.argsort(dim=1))
    assert emd(x, y).max().item() < 1e-5


@pytest.mark.parametrize("cpu_path", CPU_PATHS)
def test_auction_assignment_on_known_cost_matrix(cpu_path):
    # Optimal is the anti-diagonal (cost 0); the diagonal costs 1 per person.
    n = 5
    cost = 1.0 - torch.eye(n).flip(1)
    cost = cost + torch.eye(n) * 0.5
    perm = auction_assignment(cost[None], rel_tol=1e-3, cpu_path=cpu_path)
    assert perm[0].tolist() == [4, 3, 2, 1, 0]


def test_emd_gradient_is_mean_unit_vector_of_matched_pairs():
    x, y = _pair(3, 2, 50)
    x.requires_grad_()
    value = emd(x, y, method="exact")
    (grad,) = torch.autograd.grad(value.sum(), x)
    perm = emd_assignment(x.detach(), y, method="exact")
    diff = x.detach() - torch.gather(y, 1, perm[..., None].expand(-1, -1, 3))
    expected = diff / diff.norm(dim=-1, keepdim=True) / 50
    torch.testing.assert_close(grad, expected, rtol=1e-6, atol=1e-9)
    # Coincident points: finite (zero) gradient thanks to the eps inside the sqrt.
    same = y.clone().requires_grad_()
    (grad_same,) = torch.autograd.grad(emd(same, y, method="exact").sum(), same)
    assert bool(torch.isfinite(grad_same).all()) and grad_same.abs().max().item() == 0.0


def test_emd_errors():
    x, y = _pair(0, 2, 8)
    with pytest.raises(ValueError, match=r"equal size, got x with N=8 and y with N=7"):
        emd(x, y[:, :7])
    with pytest.raises(ValueError, match=r"same batch size, got 2 and 1"):
        emd(x, y[:1])
    with pytest.raises(ValueError, match=r"x must have shape \(B, N, 3\)"):
        emd(x[0], y[0])
    with pytest.raises(ValueError, match=r"method must be one of \('auction', 'exact'\)"):
        emd(x, y, method="sinkhorn")
    bad = x.clone()
    bad[0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"x contains 1 non-finite"):
        emd(bad, y, method="exact")
    with pytest.raises(ValueError, match=r"N=9 > 8 is too many"):
        emd_naive(torch.zeros(1, 9, 3), torch.zeros(1, 9, 3))


@pytest.mark.parametrize("cpu_path", CPU_PATHS)
def test_auction_candidate_lists_cannot_trap_it(cpu_path):
    # Every person's candidate list holds the same few objects (x is a tight cluster beside
    # y's corner): the candidate stage cannot assign everybody, the full-row stage must. For
    # the compiled path (full rows) it is the hard case of all persons wanting the same objects.
    g = torch.Generator().manual_seed(5)
    x = 0.01 * torch.rand(2, 150, 3, generator=g) - 0.5
    y = torch.rand(2, 150, 3, generator=g)
    centroid = y.mean(dim=1, keepdim=True)
    cost = torch.cdist(x - centroid, y - centroid, compute_mode="donot_use_mm_for_euclid_dist")
    perm = auction_assignment(cost, rel_tol=0.01, candidates=8, cpu_path=cpu_path)
    assert _is_permutation(perm)
    exact = emd(x.double(), y.double(), method="exact")
    approx = matched_distance(x.double(), y.double(), perm)
    assert bool((approx <= exact * 1.01).all())


def _relative_error_of(perm, x, y):
    exact = emd(x.double(), y.double(), method="exact")
    return (matched_distance(x.double(), y.double(), perm) - exact) / exact


def _cost(x, y):
    centroid = y.mean(dim=1, keepdim=True)
    return torch.cdist(x - centroid, y - centroid, compute_mode="donot_use_mm_for_euclid_dist")


@pytest.mark.parametrize("cpu_path", CPU_PATHS)
@pytest.mark.parametrize("rel_tol", [0.003, 0.05, 0.2])
@pytest.mark.parametrize("shape_like", [False, True])
def test_auction_certificate_respects_other_tolerances(rel_tol, shape_like, cpu_path):
    # The CPU auctions stop as soon as their duality certificate proves rel_tol; a looser
    # tolerance must still hold, and a tighter one must be reached.
    x, y = _pair(7, 3, 256, torch.float32, shape_like=shape_like)
    perm = auction_assignment(_cost(x, y), rel_tol=rel_tol, cpu_path=cpu_path)
    assert _is_permutation(perm)
    relative_error = _relative_error_of(perm, x, y)
    assert bool((relative_error > -1e-9).all())
    assert bool((relative_error < rel_tol).all()), relative_error


@pytest.mark.parametrize("cpu_path,candidates", [("numpy", 0), ("numpy", 32), ("numba", 0)])
def test_auction_failed_certificate_falls_back_to_guaranteed_phase(
    monkeypatch, cpu_path, candidates
):
    # An intermediate target eps far too large for the certificate: the auction must then scale
    # again on full rows (candidate lists) or run its full-row phase at the guaranteed eps
    # (full rows throughout), and still meet the bound.
    monkeypatch.setattr(numpy_module, "_TARGET_FACTOR", 60.0)
    monkeypatch.setattr(numba_module, "_TARGET_FACTOR", 60.0)
    for shape_like in (False, True):
        x, y = _pair(9, 2, 300, torch.float32, shape_like=shape_like)
        perm = auction_assignment(
            _cost(x, y), rel_tol=0.01, candidates=candidates, cpu_path=cpu_path
        )
        assert _is_permutation(perm)
        assert bool((_relative_error_of(perm, x, y) < 0.01).all())


@pytest.mark.parametrize("tail_fraction", [0.0, 0.1, 0.5])
def test_torch_auction_path_within_tolerance(tail_fraction):
    # The device auction on CPU tensors, intermediate phases run to their end (0) or stopped
    # early at different tails: the bound holds either way.
    x, y = _pair(13, 2, 200, torch.float32, shape_like=True)
    perm = auction_assignment(_cost(x, y), cpu_path="torch", phase_tail_fraction=tail_fraction)
    assert _is_permutation(perm)
    relative_error = _relative_error_of(perm, x, y)
    assert bool((relative_error > -1e-9).all()) and bool((relative_error < 0.01).all())


# ---------------------------------------------------------------- compiled CPU auction (numba)


def test_numba_is_the_cpu_auction_path():
    # numba is a dependency: without the compiled path this fails (the numpy path would run).
    import numba  # noqa: F401

    assert auction_cpu_path() == "numba"


def _exact_and_auction(x, y, **kwargs):
    perm = emd_assignment(x, y, method="auction", **kwargs)
    exact = emd(x.double(), y.double(), method="exact")
    return perm, exact, matched_distance(x.double(), y.double(), perm)


def _clouds(kind: str, seed: int, batch: int, n: int):
    g = torch.Generator().manual_seed(seed)
    if kind == "cube":
        return torch.rand(batch, n, 3, generator=g), torch.rand(batch, n, 3, generator=g)
    if kind == "shape":
        return _pair(seed, batch, n, torch.float32, shape_like=True)
    if kind == "duplicates":  # every point of x four times (ties in every row and column)
        x = torch.rand(batch, (n + 3) // 4, 3, generator=g).repeat(1, 4, 1)[:, :n]
        return x, torch.rand(batch, n, 3, generator=g)
    if kind == "self":  # a cloud against a shuffle of itself: optimum 0
        x = torch.rand(batch, n, 3, generator=g)
        return x, x[:, torch.randperm(n, generator=g)]
    if kind == "coincident":  # all of x at one point: every assignment is optimal
        return torch.full((batch, n, 3), 0.25), torch.rand(batch, n, 3, generator=g)
    if kind == "price_war":
        return price_war_clouds(batch, n, seed)
    raise ValueError(kind)


_KINDS = ("cube", "shape", "duplicates", "self", "coincident")


@pytest.mark.parametrize(
    "n,batch,kind",
    [(n, b, k) for n in (1, 2, 7, 64) for b in (1, 3) for k in _KINDS]
    + [(512, b, k) for b in (1, 3) for k in ("cube", "shape", "self")],
)
def test_numba_auction_permutation_within_tolerance(n, batch, kind):
    x, y = _clouds(kind, n + batch, batch, n)
    perm, exact, approx = _exact_and_auction(x, y)
    assert perm.shape == (batch, n) and perm.dtype == torch.int64
    assert _is_permutation(perm)
    assert bool((approx >= exact - 1e-6).all())
    assert bool((approx <= exact * 1.01 + 1e-6).all()), (approx - exact) / exact
    if kind == "self":
        assert approx.max().item() < 1e-5  # the eps floor is far below the point spacing


def test_numba_points_and_cost_paths_agree_with_the_numpy_guarantee():
    # The compiled path from points (distances built per thread), from a cost tensor, and the
    # numpy path: three valid assignments, each within 1% of exact, none below it.
    for shape_like in (False, True):
        x, y = _pair(21, 3, 400, torch.float32, shape_like=shape_like)
        exact = emd(x.double(), y.double(), method="exact")
        perms = [
            emd_assignment(x, y, method="auction"),
            auction_assignment(_cost(x, y), cpu_path="numba"),
            auction_assignment(_cost(x, y), cpu_path="numpy"),
        ]
        for perm in perms:
            assert _is_permutation(perm)
            approx = matched_distance(x.double(), y.double(), perm)
            assert bool((approx >= exact - 1e-9).all())
            assert bool((approx <= exact * 1.01).all())


def test_numba_auction_hard_case_cluster_against_cube():
    # All persons want the same few objects (a tight cluster beside a cube's corner): the
    # numpy path takes seconds here at N=512; the compiled one must still meet the bound.
    g = torch.Generator().manual_seed(3)
    x = 0.01 * torch.rand(2, 512, 3, generator=g) - 0.5
    y = torch.rand(2, 512, 3, generator=g)
    perm, exact, approx = _exact_and_auction(x, y)
    assert _is_permutation(perm)
    assert bool((approx <= exact * 1.01).all())


def test_numba_auction_gradient_flows_through_matched_pairs():
    x, y = _pair(4, 2, 64, torch.float64)
    x.requires_grad_()
    y.requires_grad_()
    value = emd(x, y, method="auction")
    grad_x, grad_y = torch.autograd.grad(value.sum(), (x, y))
    perm = emd_assignment(x.detach(), y.detach(), method="auction")
    y_matched = torch.gather(y.detach(), 1, perm[..., None].expand(-1, -1, 3))
    diff = x.detach() - y_matched
    unit = diff / diff.norm(dim=-1, keepdim=True) / 64
    torch.testing.assert_close(grad_x, unit, rtol=1e-6, atol=1e-9)
    # y's gradient is minus the same vectors, scattered to the matched points.
    expected_y = torch.zeros_like(y).scatter_(1, perm[..., None].expand(-1, -1, 3), -unit)
    torch.testing.assert_close(grad_y, expected_y, rtol=1e-6, atol=1e-9)


def test_numba_best_two_matches_numpy():
    # The lane-interleaved scan against a plain sort, on rows shorter than, equal to and longer
    # than the vectorised block, with ties.
    best_two = numba_module._nb_best_two
    lanes = numba_module._LANES
    rng = np.random.default_rng(0)
    scratch = (np.empty(lanes), np.empty(lanes), np.empty(lanes, np.int64))
    for n in (1, 2, 17, 4 * lanes - 1, 4 * lanes, 4 * lanes + 5, 513):
        for ties in (False, True):
            row = rng.random(n).astype(np.float32)
            price = rng.random(n)
            if ties:
                row = np.round(row * 4).astype(np.float32) / 4
                price = np.round(price * 4) / 4
            reduced = row.astype(np.float64) + price
            best, first, second = best_two(row, price, *scratch)
            order = np.argsort(reduced, kind="stable")
            assert best == order[0] and first == reduced[order[0]]
            assert second == (reduced[order[1]] if n > 1 else np.inf)


def test_numba_auction_bid_limit_raises():
    x, y = _pair(5, 2, 64, torch.float32)
    with pytest.raises(RuntimeError, match=r"did not converge in 64 bids"):
        auction_assignment(_cost(x, y), cpu_path="numba", max_rounds=1)


def test_all_zero_costs_terminate_on_every_cpu_path():
    # eps would be 0 (max cost 0): every CPU path must stop, with any permutation.
    for cpu_path in CPU_PATHS:
        perm = auction_assignment(torch.zeros(2, 20, 20), cpu_path=cpu_path)
        assert _is_permutation(perm)


def test_numpy_fallback_when_numba_is_missing(monkeypatch):
    from glissando.ops import compiled

    monkeypatch.setattr(compiled, "numba", None)
    assert auction_cpu_path() == "numpy"
    x, y = _pair(11, 2, 200, torch.float32, shape_like=True)
    perm, exact, approx = _exact_and_auction(x, y)
    assert _is_permutation(perm) and bool((approx <= exact * 1.01).all())
    with pytest.raises(ValueError, match=r"needs numba"):
        auction_assignment(_cost(x, y), cpu_path="numba")
    with pytest.raises(ValueError, match=r"cpu_path must be one of"):
        auction_assignment(_cost(x, y), cpu_path="cuda")


@pytest.mark.parametrize("cpu_path", CPU_PATHS)
def test_auction_empty_batch_and_bad_scale_factor(cpu_path):
    assert auction_assignment(torch.zeros(0, 5, 5), cpu_path=cpu_path).shape == (0, 5)
    with pytest.raises(ValueError, match=r"scale_factor must be > 1"):
        auction_assignment(torch.zeros(1, 5, 5), scale_factor=1.0, cpu_path=cpu_path)


def test_emd_auction_empty_batch():
    assert emd_assignment(torch.zeros(0, 5, 3), torch.zeros(0, 5, 3)).shape == (0, 5)


# ---------------------------------------------------------------- the device (torch) auction on CPU


@pytest.mark.parametrize(
    "n,batch,kind",
    [(n, b, k) for n in (1, 2, 7, 64) for b in (1, 3) for k in _KINDS]
    + [(512, 2, k) for k in ("cube", "shape", "duplicates", "self")],
)
def test_torch_auction_permutation_within_tolerance(n, batch, kind):
    # cpu_path="torch" runs the code CUDA tensors take (Jacobi rounds, candidate stage, full-row
    # last phase at eps = rel_tol x lower bound / N): a permutation, never below the optimum,
    # at most rel_tol above it.
    x, y = _clouds(kind, 100 + n + batch, batch, n)
    perm, exact, approx = _exact_and_auction(x, y, cpu_path="torch")
    assert perm.shape == (batch, n) and perm.dtype == torch.int64
    assert _is_permutation(perm)
    assert bool((approx >= exact - 1e-6).all())
    assert bool((approx <= exact * 1.01 + 1e-6).all()), (approx - exact) / exact
    if kind == "self":
        assert approx.max().item() < 1e-5


@pytest.mark.parametrize("rel_tol", [0.003, 0.05, 0.2])
def test_torch_auction_meets_other_tolerances(rel_tol):
    for shape_like in (False, True):
        x, y = _pair(17, 2, 256, torch.float32, shape_like=shape_like)
        perm = emd_assignment(x, y, rel_tol=rel_tol, cpu_path="torch")
        relative_error = _relative_error_of(perm, x, y)
        assert bool((relative_error > -1e-9).all())
        assert bool((relative_error < rel_tol).all()), relative_error


def test_torch_auction_runs_no_cpu_only_shortcut(monkeypatch):
    # The device path on CPU must be the device code: none of the CPU solvers may run.
    def forbidden(*args, **kwargs):
        raise AssertionError("a CPU-only solver ran on the device path")

    for name in ("_auction_cpu", "_auction_numba", "_auction_numba_points", "_exact_assignment"):
        monkeypatch.setattr(emd_module, name, forbidden)
    x, y = _pair(3, 2, 300, torch.float32, shape_like=True)
    perm = emd_assignment(x, y, cpu_path="torch")
    assert _is_permutation(perm)
    value = emd(x, y, cpu_path="torch")
    assert value.shape == (2,)


def test_torch_auction_gradient_flows_through_matched_pairs():
    x, y = _pair(6, 2, 96, torch.float32, shape_like=True)
    x.requires_grad_()
    y.requires_grad_()
    value = emd(x, y, cpu_path="torch")
    grad_x, grad_y = torch.autograd.grad((value * torch.tensor([1.0, 2.0])).sum(), (x, y))
    perm = emd_assignment(x.detach(), y.detach(), cpu_path="torch")
    diff = x.detach() - torch.gather(y.detach(), 1, perm[..., None].expand(-1, -1, 3))
    unit = diff / diff.norm(dim=-1, keepdim=True) / 96 * torch.tensor([1.0, 2.0])[:, None, None]
    torch.testing.assert_close(grad_x, unit, rtol=1e-5, atol=1e-7)
    expected_y = torch.zeros_like(y).scatter_(1, perm[..., None].expand(-1, -1, 3), -unit)
    torch.testing.assert_close(grad_y, expected_y, rtol=1e-5, atol=1e-7)


def test_emd_cpu_path_argument_is_checked():
    x, y = _pair(0, 1, 8, torch.float32)
    with pytest.raises(ValueError, match=r"cpu_path must be one of \('numba', 'numpy', 'torch'\)"):
        emd(x, y, cpu_path="cuda")


# ---------------------------------------------------------------- every path against exact EMD


@pytest.mark.parametrize("cpu_path", CPU_PATHS)
@pytest.mark.parametrize(
    "n,kind",
    [(1, "cube"), (3, "duplicates"), (40, "price_war"), (300, "duplicates"), (300, "price_war")]
    + [(700, k) for k in ("cube", "shape", "price_war")],
)
def test_every_path_value_and_gradient_against_exact(cpu_path, n, kind):
    # Value: never below the optimum, at most rel_tol above it. Gradient: the matched pairs'
    # unit vectors / N (the assignment is piecewise constant), which equals the exact loss's
    # gradient wherever both solvers find the same matching.
    x, y = _clouds(kind, 7 * n + 1, 2, n)
    x = x.double().requires_grad_()
    value = emd(x, y.double(), cpu_path=cpu_path)
    exact = emd(x.detach(), y.double(), method="exact")
    assert bool((value >= exact - 1e-9).all())
    assert bool((value <= exact * 1.01 + 1e-6).all()), (value - exact) / exact
    (grad,) = torch.autograd.grad((value * torch.tensor([1.0, 3.0])).sum(), x)
    perm = emd_assignment(x.detach(), y.double(), cpu_path=cpu_path)
    assert _is_permutation(perm)
    diff = x.detach() - torch.gather(y.double(), 1, perm[..., None].expand(-1, -1, 3))
    unit = diff / torch.sqrt((diff**2).sum(-1, keepdim=True) + 1e-12) / n
    torch.testing.assert_close(grad, unit * torch.tensor([1.0, 3.0])[:, None, None])


@pytest.mark.slow
def test_price_war_case_at_2048_points_every_path():
    # The case (B=2 there; B=1 here to bound the exact solver's time): the device
    # auction needed 7,162 rounds before the tail stops and certificate checks; now at most 300.
    x, y = price_war_clouds(1, 2048, 0)
    exact = emd(x.double(), y.double(), method="exact")
    for cpu_path in CPU_PATHS:
        stats = {}
        perm = auction_assignment(_cost(x, y), cpu_path=cpu_path, stats=stats)
        assert _is_permutation(perm)
        approx = matched_distance(x.double(), y.double(), perm)
        assert bool((approx >= exact - 1e-9).all()) and bool((approx <= exact * 1.01).all())
        if cpu_path == "torch":
            assert 0 < stats["rounds"] <= 300, stats


def test_device_auction_price_war_rounds_are_bounded():
    # A smaller price war (B=2, N=1024): without the tail stops of intermediate phases the
    # same schedule needs ~3x the rounds; the counts are the device auction's own.
    x, y = price_war_clouds(2, 1024, 1)
    stats = {}
    perm = auction_assignment(_cost(x, y), cpu_path="torch", stats=stats)
    unstopped = {}
    auction_assignment(_cost(x, y), cpu_path="torch", phase_tail_fraction=0.0, stats=unstopped)
    assert _is_permutation(perm)
    assert stats["rounds"] < unstopped["rounds"], (stats, unstopped)
    assert stats["syncs"] <= stats["rounds"] + 4 * stats["phases"] + 2 * stats["checks"] + 2


def _naive_jacobi_round(price, assign, owner, rows, bidders, eps, n):
    """Reference twin of torch_auction._bid_round in plain Python: each bidder's cheapest and
    second cheapest reduced cost over its full row, the highest bid per object wins (ties: the
    later bidder), previous owners evicted."""
    price, assign, owner = price.clone(), assign.clone(), owner.clone()
    bids = {}
    for slot, person in enumerate(bidders.tolist()):
        if person < 0:
            continue
        b = person // n
        reduced = [float(rows[person, j]) + float(price[b * n + j]) for j in range(n)]
        order = sorted(range(n), key=lambda j: (reduced[j], j))
        key = b * n + order[0]
        bid = float(price[key]) + (reduced[order[1]] - reduced[order[0]]) + float(eps[b])
        if key not in bids or bid >= bids[key][0]:
            bids[key] = (bid, slot, person)
    for key, (bid, _slot, person) in bids.items():
        previous = int(owner[key])
        if previous >= 0:
            assign[previous] = -1
        owner[key] = person
        assign[person] = key
        price[key] = bid
    return price, assign, owner


def test_device_bid_round_matches_naive_round():
    g = torch.Generator().manual_seed(0)
    batch, n = 2, 9
    rows = torch.rand(batch * n, n, generator=g)
    eps = torch.tensor([0.01, 0.05])
    state = torch_module._State(batch, n, torch.device("cpu"))
    state.price.copy_(torch.rand(batch * n, generator=g) * 0.3)
    # Persons 0-3 of cloud 0 and 0-2 of cloud 1 own objects 5-8 / 6-8; the rest bid.
    for person, key in [(0, 5), (1, 6), (2, 7), (3, 8), (9, 15), (10, 16), (11, 17)]:
        state.assign[person], state.owner[key] = key, person
    unassigned = (state.assign[: batch * n] < 0).nonzero().squeeze(1)
    slots = torch.cat([unassigned, torch.tensor([-1, -1])])  # with two empty slots
    owner = torch.where(state.owner[: batch * n] == batch * n, -1, state.owner[: batch * n])
    expected = _naive_jacobi_round(
        state.price.clone(), state.assign[: batch * n].clone(), owner, rows, slots, eps, n
    )
    after = torch_module._bid_round(state, rows, slots, eps)
    torch.testing.assert_close(state.price, expected[0])
    assert torch.equal(state.assign[: batch * n], expected[1])
    owner_after = torch.where(state.owner[: batch * n] == batch * n, -1, state.owner[: batch * n])
    assert torch.equal(owner_after, expected[2])
    # The returned slots are again exactly the unassigned persons (evicted ones took the
    # winners' slots).
    now_unassigned = set((state.assign[: batch * n] < 0).nonzero().squeeze(1).tolist())
    assert set(after[after >= 0].tolist()) == now_unassigned
    assert int(state.owner[batch * n]) == batch * n and int(state.assign[batch * n]) == -1


def test_device_completion_is_a_permutation_keeping_the_assignment():
    g = torch.Generator().manual_seed(2)
    batch, n = 3, 12
    rows = torch.rand(batch * n, n, generator=g)
    state = torch_module._State(batch, n, torch.device("cpu"))
    kept = {}
    for b in range(batch):
        persons = torch.randperm(n, generator=g)[: n - 2 - b]
        objects = torch.randperm(n, generator=g)[: n - 2 - b]
        for i, j in zip(persons.tolist(), objects.tolist()):
            state.assign[b * n + i], state.owner[b * n + j] = b * n + j, b * n + i
            kept[b * n + i] = b * n + j
    left = (state.assign[: batch * n] < 0).nonzero().squeeze(1)
    active = torch.ones(batch * n, dtype=torch.bool)
    completed = torch_module._complete(state, rows, left, active)
    perm = (completed - state.base).view(batch, n)
    assert _is_permutation(perm)
    assert all(int(completed[i]) == j for i, j in kept.items())


def test_certificate_bounds_are_lower_bounds_of_the_optimum():
    from glissando.ops.emd.certificate import dual_bound, row_best, tightened_dual

    x, y = _pair(8, 3, 60, torch.float64)
    cost = torch.cdist(x, y)
    perm = emd_assignment(x, y, method="exact")
    optimum = cost.gather(2, perm[..., None])[..., 0].sum(dim=1)
    g = torch.Generator().manual_seed(1)
    for scale in (0.0, 0.1, 1.0):
        price = scale * torch.rand(3, 60, generator=g, dtype=torch.float64)
        best, dual = dual_bound(cost, price)
        rows_only = best.sum(dim=1) - price.sum(dim=1)
        torch.testing.assert_close(best, (cost + price[:, None, :]).amin(dim=2))
        assert bool((dual >= rows_only - 1e-12).all())
        assert bool((dual <= optimum + 1e-9).all())
        torch.testing.assert_close(tightened_dual(cost, row_best(cost, price)), dual)


def test_phase_tail_fraction_is_checked():
    with pytest.raises(ValueError, match=r"phase_tail_fraction must be in \[0, 1\), got 1.5"):
        auction_assignment(torch.zeros(1, 4, 4), cpu_path="torch", phase_tail_fraction=1.5)
