"""Chamfer distance: the memory-bounded version against the full-matrix twin."""

from __future__ import annotations

import pytest
import torch

from glissando.ops import chamfer_distance, chamfer_distance_naive, nearest_neighbor_indices


def _pair(seed: int, batch: int, n: int, m: int, dtype=torch.float64, offset: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(batch, n, 3, generator=g, dtype=torch.float64) + offset
    y = torch.rand(batch, m, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1 + offset
    return x.to(dtype).requires_grad_(), y.to(dtype).requires_grad_()


def _value_and_grads(fn, x, y, weights):
    value = fn(x, y)
    gx, gy = torch.autograd.grad((value * weights).sum(), (x, y))
    return value.detach(), gx, gy


@pytest.mark.parametrize(
    "batch,n,m",
    [(1, 1, 1), (1, 5, 9), (2, 64, 64), (3, 300, 77), (2, 1000, 2048), (1, 2048, 2048)],
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_chamfer_matches_naive_values_and_gradients(batch, n, m, dtype):
    x, y = _pair(batch * 1000 + n + m, batch, n, m, dtype)
    weights = torch.arange(1, batch + 1, dtype=dtype)
    fast = _value_and_grads(chamfer_distance, x, y, weights)
    naive = _value_and_grads(chamfer_distance_naive, x, y, weights)
    tol = {"rtol": 1e-10, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-7}
    for a, b in zip(fast, naive):
        torch.testing.assert_close(a, b, **tol)


def test_chamfer_convention_by_hand():
    # x = {0}; y = {(1,0,0), (0,2,0)}: x->y: min(1, 4) = 1; y->x: mean(1, 4) = 2.5; sum 3.5.
    x = torch.zeros(1, 1, 3)
    y = torch.tensor([[[1.0, 0, 0], [0, 2.0, 0]]])
    assert chamfer_distance(x, y).item() == pytest.approx(3.5)
    assert chamfer_distance(y, x).item() == pytest.approx(3.5)
    assert chamfer_distance(y, y).item() == 0.0


def test_chamfer_far_from_origin_and_symmetric():
    # The matmul expansion used to propose candidates loses precision far from the origin; the
    # centring plus exact re-check must keep the result equal to the naive one.
    x, y = _pair(7, 2, 500, 400, torch.float32, offset=1000.0)
    torch.testing.assert_close(chamfer_distance(x, y), chamfer_distance_naive(x, y))
    torch.testing.assert_close(chamfer_distance(x, y), chamfer_distance(y, x))


@pytest.mark.parametrize("search", ["topk", "bound", "numba"])
def test_nearest_indices_independent_of_block_size_and_ties_lowest(search):
    x, y = _pair(3, 2, 90, 517, torch.float32)
    ref = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).argmin(dim=2)
    for block in (1, 517, 10_000, 1 << 22):
        found = nearest_neighbor_indices(x, y, block_elements=block, search=search)
        assert torch.equal(found, ref)
    # Exact ties (duplicated targets) resolve to the lowest index, as torch.min does.
    y_dup = torch.cat([y, y], dim=1)
    assert torch.equal(nearest_neighbor_indices(x, y_dup, search=search), ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "case", ["uniform", "collapsed", "far", "grid", "demo"], ids=lambda case: case
)
def test_bounded_search_finds_the_explicit_nearest_point(case, dtype):
    # The CPU search (a rounding bound instead of 4 candidates) against the explicit argmin,
    # where near-ties are common: a cloud collapsed to a point (an untrained decoder), far
    # from the origin, lattice points (exact ties) and the demo's sizes (32 x 512 points).
    g = torch.Generator().manual_seed(7)
    b, n, m = (32, 512, 512) if case == "demo" else (3, 200, 300)
    x = torch.rand(b, n, 3, generator=g, dtype=torch.float64) - 0.5
    y = torch.rand(b, m, 3, generator=g, dtype=torch.float64) - 0.5
    if case == "collapsed":
        x = 1e-4 * x
        y = 1e-3 * y
    elif case == "far":
        x, y = x + 40.0, y + 40.0
    elif case == "grid":
        x, y = (x * 8).round() / 8, (y * 4).round() / 4
    x, y = x.to(dtype), y.to(dtype)
    ref = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).argmin(dim=2)
    assert torch.equal(nearest_neighbor_indices(x, y, search="bound"), ref)
    # The compiled CPU search: the explicit distance itself, ties to the lowest index.
    assert torch.equal(nearest_neighbor_indices(x, y, search="numba"), ref)
    # topk: a nearest point too; on the lattice, where more than its 4 candidates can
    # tie, not always the lowest index of the tied ones.
    distance = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)
    topk = nearest_neighbor_indices(x, y, search="topk")
    found = distance.gather(2, topk[..., None]).squeeze(-1)
    torch.testing.assert_close(found, distance.gather(2, ref[..., None]).squeeze(-1))
    if case == "demo":  # the demo's Chamfer loss: values and gradients against the full matrix
        xr, yr = x.clone().requires_grad_(), y.clone().requires_grad_()
        weights = torch.rand(b, generator=g, dtype=torch.float64).to(dtype)
        fast = _value_and_grads(chamfer_distance, xr, yr, weights)
        naive = _value_and_grads(chamfer_distance_naive, xr, yr, weights)
        for a, c in zip(fast, naive):
            torch.testing.assert_close(a, c)


def test_nearest_search_auto_is_the_compiled_search_on_cpu(monkeypatch):
    # The compiled search measured ~9x faster than the top-4 one on the demo's clouds and the
    # bound search slower (docs/results.md): auto picks the first for CPU floats, never the
    # bound search, and the top-4 search where the compiled one cannot run (bfloat16).
    from glissando.ops import chamfer, nearest_cpu

    calls = []
    real_bound = chamfer._bounded_nearest
    monkeypatch.setattr(
        chamfer, "_bounded_nearest", lambda *a: calls.append("bound") or real_bound(*a)
    )
    real_compiled = nearest_cpu.nearest_indices_cpu
    monkeypatch.setattr(
        nearest_cpu, "nearest_indices_cpu", lambda *a: calls.append("numba") or real_compiled(*a)
    )
    x, y = _pair(1, 2, 20, 30, torch.float32)
    nearest_neighbor_indices(x, y)
    assert calls == ["numba"]
    nearest_neighbor_indices(x.to(torch.bfloat16), y.to(torch.bfloat16))
    assert calls == ["numba"]
    nearest_neighbor_indices(x, y, search="bound")
    assert calls == ["numba", "bound"]
    with pytest.raises(ValueError, match="search must be auto or one of"):
        nearest_neighbor_indices(x, y, search="fast")


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("batch,n,m", [(1, 1, 1), (3, 7, 1), (5, 33, 64), (4, 512, 512)])
def test_the_compiled_search_is_the_explicit_argmin_on_any_thread_count(threads, batch, n, m):
    x, y = _pair(batch + n + m, batch, n, m, torch.float32)
    x, y = x.detach(), y.detach()
    ref = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).argmin(dim=2)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        assert torch.equal(nearest_neighbor_indices(x, y, search="numba"), ref)
    finally:
        torch.set_num_threads(previous)
    empty = torch.zeros(0, 4, 3)
    assert nearest_neighbor_indices(empty, torch.zeros(0, 5, 3), search="numba").shape == (0, 4)


def test_chamfer_errors():
    x, y = _pair(0, 2, 10, 12)
    with pytest.raises(ValueError, match=r"x must have shape \(B, N, 3\)"):
        chamfer_distance(x[0], y)
    with pytest.raises(ValueError, match=r"same batch size, got 2 and 1"):
        chamfer_distance(x, y[:1])
    with pytest.raises(ValueError, match=r"same dtype"):
        chamfer_distance(x, y.float())
    bad = y.detach().clone()
    bad[1, 4, 1] = float("inf")
    with pytest.raises(ValueError, match=r"y contains 1 non-finite"):
        chamfer_distance(x, bad)
    with pytest.raises(ValueError, match=r"at least one point"):
        chamfer_distance(x, y[:, :0])
