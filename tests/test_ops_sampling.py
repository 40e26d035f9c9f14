"""Farthest-point sampling, ball query and the point hierarchy: fast paths against their twins."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from glissando.ops import (
    ball_query,
    ball_query_naive,
    ball_query_torch,
    build_point_hierarchy,
    farthest_point_sample,
    farthest_point_sample_naive,
    farthest_point_sample_torch,
)


def _cloud(seed: int, batch: int, n: int, scale: float = 1.0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(batch, n, 3, generator=g, dtype=torch.float64) - 0.5) * scale).to(dtype)


def _gather(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return torch.gather(points, 1, index[..., None].expand(-1, -1, 3))


# ---------------------------------------------------------------- farthest-point sampling


@pytest.mark.parametrize("batch,n_points", [(1, 1), (1, 7), (2, 64), (3, 500), (2, 2048)])
def test_fps_three_paths_identical_over_seeds(batch, n_points):
    for seed in range(8 if n_points <= 64 else 3):
        xyz = _cloud(seed, batch, n_points, scale=[1e-3, 1.0, 50.0][seed % 3])
        n = max(1, n_points // [1, 3, 8][seed % 3]) if n_points <= 500 else 512
        start = (7 * seed) % n_points
        fast = farthest_point_sample(xyz, n, start)
        assert fast.dtype == torch.int64 and fast.shape == (batch, n)
        assert torch.equal(fast, farthest_point_sample_torch(xyz, n, start)), seed
        if batch * n <= 400:  # the numpy reference loop is slow
            assert torch.equal(fast, farthest_point_sample_naive(xyz, n, start)), seed
        assert bool((fast[:, 0] == start).all())


def test_fps_is_greedy_max_min():
    # Independent of all three implementations: check the defining property step by step.
    xyz = _cloud(3, 1, 300, dtype=torch.float64)
    idx = farthest_point_sample(xyz, 40, start=5)[0]
    pts = xyz[0].to(torch.float32).to(torch.float64)
    assert len(set(idx.tolist())) == 40
    for i in range(1, 40):
        d = torch.cdist(pts, pts[idx[:i]]).min(dim=1).values
        assert d[idx[i]] == pytest.approx(d.max().item(), rel=1e-6)


def test_fps_ties_go_to_largest_index():
    grid = torch.stack(
        torch.meshgrid(torch.arange(4.0), torch.arange(4.0), torch.arange(4.0), indexing="ij"), -1
    ).reshape(1, -1, 3)
    for start in (0, 21, 63):
        fast = farthest_point_sample(grid, 30, start)
        assert torch.equal(fast, farthest_point_sample_torch(grid, 30, start))
        assert torch.equal(fast, farthest_point_sample_naive(grid, 30, start))
    # From corner 0 the farthest point is the opposite corner, unique: 63.
    assert farthest_point_sample(grid, 2, 0)[0, 1].item() == 63
    # Duplicates: once all distinct points are taken, all distances are 0 and the last index wins.
    dup = torch.zeros(1, 6, 3)
    dup[0, 2] = 1.0
    expected = torch.tensor([[0, 2, 5, 5, 5]])
    for fn in (farthest_point_sample, farthest_point_sample_torch, farthest_point_sample_naive):
        assert torch.equal(fn(dup, 5, 0), expected)


def test_fps_float64_input_uses_float32_distances():
    xyz = _cloud(11, 2, 400, dtype=torch.float64)
    assert torch.equal(farthest_point_sample(xyz, 50), farthest_point_sample_torch(xyz.float(), 50))


def test_fps_errors():
    xyz = _cloud(0, 2, 10)
    with pytest.raises(ValueError, match=r"n=11 exceeds the number of points N=10"):
        farthest_point_sample(xyz, 11)
    with pytest.raises(ValueError, match=r"xyz must have shape \(B, N, 3\)"):
        farthest_point_sample(xyz[0], 3)
    with pytest.raises(ValueError, match=r"start=10 is out of range"):
        farthest_point_sample_torch(xyz, 3, start=10)
    with pytest.raises(ValueError, match=r"n must be a positive integer"):
        farthest_point_sample(xyz, 0)
    bad = xyz.clone()
    bad[1, 3, 2] = float("nan")
    with pytest.raises(ValueError, match=r"xyz contains 1 non-finite"):
        farthest_point_sample(bad, 3)


# ---------------------------------------------------------------- ball query


@pytest.mark.parametrize(
    "batch,n_points,n_centers,radius,k",
    [(1, 1, 1, 0.1, 4), (1, 30, 10, 0.3, 8), (2, 200, 64, 0.15, 16), (3, 2048, 256, 0.1, 32)],
)
def test_ball_query_twins_identical(batch, n_points, n_centers, radius, k):
    for seed in range(4):
        xyz = _cloud(seed, batch, n_points)
        subset = _gather(xyz, farthest_point_sample(xyz, min(n_centers, n_points)))
        anywhere = _cloud(100 + seed, batch, n_centers, scale=1.5)  # some with empty balls
        for centers in (subset, anywhere):
            fast = ball_query(xyz, centers, radius, k)
            assert fast.dtype == torch.int64 and fast.shape == (batch, centers.shape[1], k)
            assert torch.equal(fast, ball_query_torch(xyz, centers, radius, k)), seed
            if n_points * centers.shape[1] * batch <= 20_000:
                assert torch.equal(fast, ball_query_naive(xyz, centers, radius, k)), seed


def test_ball_query_rule_by_example():
    # Points on the x axis at 0, 0.5, 1, 0.25 (exact in float32); radius 0.5 (r^2 = 0.25 exact).
    xyz = torch.tensor([[[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0.25, 0, 0]]])
    centers = torch.tensor([[[0.0, 0, 0], [0.75, 0, 0], [5.0, 0, 0], [3.0, 0, 0]]])
    for fn in (ball_query, ball_query_torch, ball_query_naive):
        out = fn(xyz, centers, 0.5, 3)
        # Centre 0: point 1 lies at distance exactly r, excluded (d^2 < r^2); hits 0, 3; pad.
        assert out[0, 0].tolist() == [0, 3, 0]
        # Centre 0.75: hits 1 (0.25 away), 2 (0.25 away); 3 is exactly 0.5 away: excluded.
        assert out[0, 1].tolist() == [1, 2, 1]
        # No point within 0.5 of 5.0 or 3.0: the nearest point (index 2) repeated.
        assert out[0, 2].tolist() == [2, 2, 2]
        assert out[0, 3].tolist() == [2, 2, 2]
    # More hits than k: the first k in index order.
    dense = torch.zeros(1, 10, 3)
    assert ball_query(dense, dense[:, :1], 0.1, 4)[0, 0].tolist() == [0, 1, 2, 3]


def test_ball_query_errors():
    xyz, centers = _cloud(0, 2, 10), _cloud(1, 3, 4)
    with pytest.raises(ValueError, match=r"same batch size, got 2 and 3"):
        ball_query(xyz, centers, 0.1, 4)
    with pytest.raises(ValueError, match=r"radius must be a positive finite number"):
        ball_query(xyz, centers[:2], -1.0, 4)
    with pytest.raises(ValueError, match=r"k must be a positive integer"):
        ball_query_torch(xyz, centers[:2], 0.1, 0)
    with pytest.raises(ValueError, match=r"centers must have shape \(B, N, 3\)"):
        ball_query(xyz, centers[:2, :, :2], 0.1, 4)


# ---------------------------------------------------------------- hierarchy


def _hierarchy_with_torch_twins(xyz, npoints, radii, nsamples, start=0):
    fps_levels, group_levels, points = [], [], xyz
    for n, r, k in zip(npoints, radii, nsamples):
        fps = farthest_point_sample_torch(points, n, start)
        centers = _gather(points, fps)
        fps_levels.append(fps)
        group_levels.append(ball_query_torch(points, centers, r, k))
        points = centers
    return fps_levels, group_levels


def test_hierarchy_numpy_torch_and_twins_identical():
    npoints, radii, nsamples = [512, 128, 32, 8], [0.05, 0.1, 0.2, 0.4], [32, 16, 16, 8]
    xyz = _cloud(5, 2, 2048)
    h_np = build_point_hierarchy(xyz.numpy(), npoints, radii, nsamples, start=3)
    h_torch = build_point_hierarchy(xyz, npoints, radii, nsamples, start=3)
    fps_twin, group_twin = _hierarchy_with_torch_twins(xyz, npoints, radii, nsamples, start=3)
    for level, (n, k) in enumerate(zip(npoints, nsamples)):
        assert isinstance(h_np["fps"][level], np.ndarray)
        assert h_np["fps"][level].dtype == np.int64 and h_np["fps"][level].shape == (2, n)
        assert h_np["group"][level].shape == (2, n, k)
        assert np.array_equal(h_np["fps"][level], h_torch["fps"][level].numpy())
        assert np.array_equal(h_np["group"][level], h_torch["group"][level].numpy())
        assert np.array_equal(h_np["fps"][level], fps_twin[level].numpy())
        assert np.array_equal(h_np["group"][level], group_twin[level].numpy())
    # Level 2's groups index level 1's points: all indices < npoints[0].
    assert h_np["group"][1].max() < npoints[0]


def test_hierarchy_unbatched_matches_batched():
    xyz = _cloud(9, 3, 300).numpy()
    args = ([100, 20], [0.2, 0.4], [16, 8])
    batched = build_point_hierarchy(xyz, *args)
    for b in range(3):
        single = build_point_hierarchy(xyz[b], *args)
        assert single["fps"][0].shape == (100,) and single["group"][1].shape == (20, 8)
        for key in ("fps", "group"):
            for level in range(2):
                assert np.array_equal(single[key][level], batched[key][level][b])


def test_hierarchy_errors():
    xyz = _cloud(0, 1, 50).numpy()
    with pytest.raises(ValueError, match=r"one entry per level"):
        build_point_hierarchy(xyz, [10, 5], [0.1], [8, 8])
    with pytest.raises(ValueError, match=r"npoints\[1\]=20: level 2 must sample between 1 and"):
        build_point_hierarchy(xyz, [10, 20], [0.1, 0.2], [8, 8])
    with pytest.raises(ValueError, match=r"radii\[0\]=0.0 must be a positive"):
        build_point_hierarchy(xyz, [10], [0.0], [8])
    with pytest.raises(ValueError, match=r"start=12 is out of range for the 10 points of level 1"):
        build_point_hierarchy(xyz, [10, 5], [0.1, 0.2], [8, 8], start=12)
    with pytest.raises(ValueError, match=r"shape \(N, 3\) or \(B, N, 3\)"):
        build_point_hierarchy(xyz[..., :2], [10], [0.1], [8])
    bad = xyz.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match=r"non-finite"):
        build_point_hierarchy(bad, [10], [0.1], [8])
