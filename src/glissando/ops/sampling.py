"""Farthest-point sampling and ball query (the index ops of PointNet++ set abstraction).

Both ops have a CPU fast path (``fpsample`` / ``scipy.spatial.cKDTree``), a vectorised torch twin
(``*_torch``, for GPU tensors) and an obviously-correct per-cloud loop (``*_naive``). All three
return **identical indices**; this is what lets DataLoader workers precompute the hierarchy on the
CPU while the model recomputes it on the GPU when given none.

Arithmetic convention (shared by every path, so ties and near-ties resolve identically):
coordinates are cast to float32 and a squared distance is computed in float32 as
``(dx*dx + dy*dy) + dz*dz`` with each operation rounded separately (no fused multiply-add, no
``cdist``/matmul expansion). This is exactly what ``fpsample.fps_sampling`` does internally
(verified index-for-index on random clouds, see tests/test_ops_sampling.py).
"""

from __future__ import annotations

import numpy as np
import torch

from glissando.ops._checks import (
    check_points,
    check_positive_float,
    check_positive_int,
    check_same_batch,
)

__all__ = [
    "farthest_point_sample",
    "farthest_point_sample_torch",
    "farthest_point_sample_naive",
    "ball_query",
    "ball_query_torch",
    "ball_query_naive",
]

# Elements of the (B, m, N) distance block that ball_query_torch materialises at once (~16 MB
# per float32 tensor): keeps memory bounded for large M x N without hurting speed.
_BALL_QUERY_BLOCK = 1 << 22


def _check_fps_args(xyz: torch.Tensor, n: int, start: int) -> tuple[int, int]:
    check_points("xyz", xyz)
    n = check_positive_int("n", n)
    num_points = xyz.shape[1]
    if n > num_points:
        raise ValueError(f"n={n} exceeds the number of points N={num_points} in xyz")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
        raise ValueError(f"start must be an integer point index, got {start!r}")
    if not 0 <= int(start) < num_points:
        raise ValueError(f"start={start} is out of range for N={num_points} points")
    return n, int(start)


def _squared_distances_f32(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(..., N, 3) float32 and (..., 3) float32 -> (..., N) float32, as (dx^2 + dy^2) + dz^2."""
    dx = points[..., 0] - center[..., None, 0]
    dy = points[..., 1] - center[..., None, 1]
    dz = points[..., 2] - center[..., None, 2]
    return (dx * dx + dy * dy) + dz * dz


def _fps_numpy(points: np.ndarray, n: int, start: int) -> np.ndarray:
    """fpsample over a batch: (B, N, 3) -> (B, n) int64. fpsample casts to float32 itself."""
    import fpsample

    out = np.empty((points.shape[0], n), dtype=np.int64)
    for b in range(points.shape[0]):
        out[b] = fpsample.fps_sampling(points[b], n, start_idx=int(start)).astype(np.int64)
    return out


def farthest_point_sample(xyz: torch.Tensor, n: int, start: int = 0) -> torch.Tensor:
    """Farthest-point sampling: greedy max-min subset of each cloud, starting at index ``start``.

    Step 0 picks ``start``; step i picks the point whose squared distance to the nearest already
    picked point is largest. Ties go to the **largest** index (fpsample's rule, reproduced by every
    path). Distances in float32 (module docstring). Once all distinct points are picked the
    remaining distances are all 0 and the last index is repeated, as fpsample does.

    Args:
        xyz: (B, N, 3) float tensor, any unit.
        n: number of samples, 1 <= n <= N.
        start: index of the first sample (the same for every cloud in the batch).

    Returns:
        (B, n) int64 indices into ``xyz`` on ``xyz``'s device. CPU tensors use ``fpsample``
        (3-15x faster than the torch loop), other devices ``farthest_point_sample_torch``.
    """
    n, start = _check_fps_args(xyz, n, start)
    if xyz.device.type != "cpu":
        return farthest_point_sample_torch(xyz, n, start)
    points = xyz.detach().to(torch.float32).numpy()
    return torch.from_numpy(_fps_numpy(points, n, start))


def farthest_point_sample_torch(xyz: torch.Tensor, n: int, start: int = 0) -> torch.Tensor:
    """Torch twin of :func:`farthest_point_sample` (same indices), vectorised over the batch.

    One (B, N) distance update per sample: O(n N) work, n sequential steps, runs on any device.
    """
    n, start = _check_fps_args(xyz, n, start)
    points = xyz.detach().to(torch.float32)
    batch, num_points, _ = points.shape
    px, py, pz = (points[..., k].contiguous() for k in range(3))
    batch_index = torch.arange(batch, device=points.device)
    point_index = torch.arange(num_points, device=points.device).expand(batch, num_points)
    no_index = torch.full_like(point_index, -1)
    min_dist = torch.full((batch, num_points), float("inf"), device=points.device)
    out = torch.empty((batch, n), dtype=torch.int64, device=points.device)
    current = torch.full((batch,), start, dtype=torch.int64, device=points.device)
    for i in range(n):
        out[:, i] = current
        if i == n - 1:
            break
        center = points[batch_index, current]  # (B, 3)
        dx = px - center[:, 0:1]
        dy = py - center[:, 1:2]
        dz = pz - center[:, 2:3]
        dist = (dx * dx + dy * dy) + dz * dz
        min_dist = torch.minimum(min_dist, dist)
        best = min_dist.max(dim=1, keepdim=True).values
        # Largest index among the maxima (fpsample's tie rule), independent of argmax's rule.
        current = torch.where(min_dist == best, point_index, no_index).max(dim=1).values
    return out


def farthest_point_sample_naive(xyz: torch.Tensor, n: int, start: int = 0) -> torch.Tensor:
    """Plain greedy FPS, one cloud and one step at a time in numpy float32 (the reference)."""
    n, start = _check_fps_args(xyz, n, start)
    points = xyz.detach().cpu().to(torch.float32).numpy()
    out = np.empty((points.shape[0], n), dtype=np.int64)
    for b in range(points.shape[0]):
        cloud = points[b]
        min_dist = np.full(cloud.shape[0], np.inf, dtype=np.float32)
        chosen = start
        for i in range(n):
            out[b, i] = chosen
            min_dist = np.minimum(min_dist, _squared_distances_f32(cloud, cloud[chosen]))
            maxima = np.flatnonzero(min_dist == min_dist.max())
            chosen = int(maxima[-1])
    return torch.from_numpy(out).to(xyz.device)


def _check_ball_query_args(
    xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int
) -> tuple[float, int]:
    check_points("xyz", xyz)
    check_points("centers", centers)
    check_same_batch("xyz", xyz, "centers", centers)
    return check_positive_float("radius", radius), check_positive_int("k", k)


def _radius2_f32(radius: float) -> np.float32:
    """The float32 threshold every path compares float32 squared distances with (d^2 < r^2)."""
    return np.float32(radius * radius)


def _ball_query_numpy(points: np.ndarray, centers: np.ndarray, radius: float, k: int) -> np.ndarray:
    """cKDTree ball query over a batch: float32 (B, N, 3), (B, M, 3) -> (B, M, k) int64."""
    from scipy.spatial import cKDTree

    points = np.ascontiguousarray(points, dtype=np.float32)
    centers = np.ascontiguousarray(centers, dtype=np.float32)
    batch, num_centers = centers.shape[:2]
    num_points = points.shape[1]
    radius2 = _radius2_f32(radius)
    # The tree (float64, `<=`) only proposes candidates: its radius is widened far beyond float32
    # rounding (relative error of the float32 d^2 is < 1e-6) so that no point with float32
    # d^2 < r^2 is missed; the exact float32 rule then decides.
    search_radius = radius * (1.0 + 1e-5) + 1e-12
    out = np.empty((batch, num_centers, k), dtype=np.int64)
    for b in range(batch):
        tree = cKDTree(points[b].astype(np.float64))
        lists = tree.query_ball_point(centers[b].astype(np.float64), search_radius)
        counts = np.fromiter((len(c) for c in lists), dtype=np.int64, count=num_centers)
        cand = np.fromiter((j for c in lists for j in c), dtype=np.int64, count=int(counts.sum()))
        owner = np.repeat(np.arange(num_centers), counts)
        diff = points[b][cand] - centers[b][owner]
        d2 = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
        keep = d2 < radius2
        cand, owner = cand[keep], owner[keep]
        order = np.argsort(owner * num_points + cand, kind="stable")
        cand, owner = cand[order], owner[order]
        hits = np.bincount(owner, minlength=num_centers)
        first_of_owner = np.cumsum(hits) - hits
        rank = np.arange(cand.size) - first_of_owner[owner]
        take = rank < k
        block = np.full((num_centers, k), -1, dtype=np.int64)
        block[owner[take], rank[take]] = cand[take]
        empty = hits == 0
        if empty.any():
            # No point strictly inside the ball: use the nearest point (lowest index on ties).
            d2_empty = _squared_distances_f32(points[b][None], centers[b][empty])  # (E, N)
            block[empty, 0] = np.argmin(d2_empty, axis=1)
        first = block[:, :1]
        out[b] = np.where(block < 0, first, block)
    return out


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Indices of the first ``k`` points (in index order) strictly inside a ball around each centre.

    PointNet++'s rule: point j belongs to centre c when ``|x_j - c|^2 < radius^2`` (float32, see
    module docstring); the hits are taken in increasing index order, and when there are fewer than
    ``k`` the row is padded with the first hit. A centre with no point inside its ball (impossible
    when the centres are points of ``xyz``) gets its nearest point (lowest index on ties) repeated
    ``k`` times (PointNet++'s CUDA kernel would leave index 0 there: an arbitrary point).

    Args:
        xyz: (B, N, 3) float tensor.
        centers: (B, M, 3) float tensor, same unit as ``xyz``.
        radius: ball radius (> 0), same unit.
        k: number of indices per centre (>= 1; may exceed N, padding then applies).

    Returns:
        (B, M, k) int64 indices into ``xyz``'s points, on ``xyz``'s device. CPU tensors use
        ``scipy.spatial.cKDTree``, other devices :func:`ball_query_torch`; both give the same.
    """
    radius, k = _check_ball_query_args(xyz, centers, radius, k)
    if xyz.device.type != "cpu":
        return ball_query_torch(xyz, centers, radius, k)
    points = xyz.detach().to(torch.float32).numpy()
    ctrs = centers.detach().to(torch.float32).numpy()
    return torch.from_numpy(_ball_query_numpy(points, ctrs, radius, k))


def ball_query_torch(
    xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int
) -> torch.Tensor:
    """Torch twin of :func:`ball_query` (identical indices); brute force in (B, m, N) blocks."""
    radius, k = _check_ball_query_args(xyz, centers, radius, k)
    points = xyz.detach().to(torch.float32)
    ctrs = centers.detach().to(torch.float32)
    batch, num_points, _ = points.shape
    num_centers = ctrs.shape[1]
    device = points.device
    radius2 = torch.tensor(float(_radius2_f32(radius)), dtype=torch.float32, device=device)
    px, py, pz = (points[:, None, :, j] for j in range(3))  # (B, 1, N)
    point_index = torch.arange(num_points, device=device)
    sentinel = torch.tensor(num_points, device=device)
    k_found = min(k, num_points)
    out = torch.empty((batch, num_centers, k), dtype=torch.int64, device=device)
    step = max(1, _BALL_QUERY_BLOCK // max(1, batch * num_points))
    for lo in range(0, num_centers, step):
        c = ctrs[:, lo : lo + step]  # (B, m, 3)
        dx = px - c[..., 0:1]
        dy = py - c[..., 1:2]
        dz = pz - c[..., 2:3]
        d2 = (dx * dx + dy * dy) + dz * dz  # (B, m, N)
        order = torch.where(d2 < radius2, point_index, sentinel)
        first_k = order.topk(k_found, dim=-1, largest=False, sorted=True).values
        first = first_k[..., :1]
        nearest = d2.argmin(dim=-1, keepdim=True)  # torch.argmin: first minimum, as np.argmin
        first = torch.where(first == sentinel, nearest, first)
        block = torch.where(first_k == sentinel, first, first_k)
        if k_found < k:
            block = torch.cat([block, first.expand(-1, -1, k - k_found)], dim=-1)
        out[:, lo : lo + step] = block
    return out


def ball_query_naive(
    xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int
) -> torch.Tensor:
    """Line-by-line reference of :func:`ball_query`: one centre at a time in numpy float32."""
    radius, k = _check_ball_query_args(xyz, centers, radius, k)
    points = xyz.detach().cpu().to(torch.float32).numpy()
    ctrs = centers.detach().cpu().to(torch.float32).numpy()
    radius2 = _radius2_f32(radius)
    out = np.empty(ctrs.shape[:2] + (k,), dtype=np.int64)
    for b in range(points.shape[0]):
        for m in range(ctrs.shape[1]):
            d2 = _squared_distances_f32(points[b], ctrs[b, m])
            hits = [j for j in range(points.shape[1]) if d2[j] < radius2][:k]
            if not hits:
                hits = [int(np.argmin(d2))]
            out[b, m] = hits + [hits[0]] * (k - len(hits))
    return torch.from_numpy(out).to(xyz.device)
