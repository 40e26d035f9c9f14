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


def test_nearest_indices_independent_of_block_size_and_ties_lowest():
    x, y = _pair(3, 2, 90, 517, torch.float32)
    ref = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).argmin(dim=2)
    for block in (1, 517, 10_000, 1 << 22):
        assert torch.equal(nearest_neighbor_indices(x, y, block_elements=block), ref)
    # Exact ties (duplicated targets) resolve to the lowest index, as torch.min does.
    y_dup = torch.cat([y, y], dim=1)
    assert torch.equal(nearest_neighbor_indices(x, y_dup), ref)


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
