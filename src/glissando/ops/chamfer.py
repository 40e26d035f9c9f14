"""Chamfer distance between point clouds (docs/formats.md 4 convention).

Convention (PyTorch3D / SPD / Total3D, the one this project reports): for clouds x (N points) and
y (M points)

    CD(x, y) = mean_i min_j |x_i - y_j|^2  +  mean_j min_i |x_i - y_j|^2

i.e. **squared** Euclidean nearest-neighbour distances, **mean** per direction, the two
directions **summed**. Units: squared input units (reports multiply by 1000 on NOCS-normalised
shapes).

``chamfer_distance`` is memory-bounded: the nearest-neighbour indices are found under
``torch.no_grad`` in row blocks of the distance matrix (never stored whole, never part of the
autograd graph), then only the N + M matched pairs are gathered and differentiated. The gradient is
the same as that of the full-matrix ``chamfer_distance_naive`` (autograd through ``min`` routes the
gradient to the arg-min pair, which is exactly the pair gathered here).
"""

from __future__ import annotations

import torch

from glissando.ops import nearest_cpu
from glissando.ops._checks import check_points, check_same_batch

__all__ = ["chamfer_distance", "chamfer_distance_naive", "nearest_neighbor_indices"]

# Elements of one (B, rows, M) block of the distance matrix (16 MB in float32).
_BLOCK_ELEMENTS = 1 << 22
# Candidates per row kept from the fast matmul-expanded distances before the exact re-check.
_CANDIDATES = 4


def _check(x: torch.Tensor, y: torch.Tensor) -> None:
    check_points("x", x)
    check_points("y", y)
    check_same_batch("x", x, "y", y)
    if x.dtype != y.dtype:
        raise ValueError(f"x and y must have the same dtype, got {x.dtype} and {y.dtype}")


#: ``nearest_neighbor_indices(search=...)`` choices besides "auto".
NEAREST_SEARCHES = ("topk", "bound", "numba")
# Rounding-error bound of the expansion and of the explicit distance, in units of
# eps * ((|x_c| + max |y_c|)^2 + (|x| + max |y|)^2) (about 4x the worst case of both).
_BOUND_FACTOR = 64.0


@torch.no_grad()
def nearest_neighbor_indices(
    x: torch.Tensor,
    y: torch.Tensor,
    block_elements: int = _BLOCK_ELEMENTS,
    search: str = "auto",
) -> torch.Tensor:
    """Index of the nearest point of ``y`` for every point of ``x``: (B,N,3),(B,M,3) -> (B,N).

    Exact with respect to the explicit squared distance ``((x_i - y_j)**2).sum(-1)`` in the input
    dtype, ties to the lowest index (as ``torch.min`` in the naive twin): candidates are the
    ``_CANDIDATES`` smallest entries of the BLAS-friendly expansion
    ``|y_j|^2 - 2 x_i . y_j`` (its rounding error is far below the gaps between the 4 nearest
    neighbours except in exact-tie cases, which the re-check resolves), then the candidates'
    explicit distances decide. Memory: one (B, rows, M) block at a time, ``block_elements`` total.

    ``search="bound"`` replaces the 4 candidates by a rounding-error bound: a row whose
    expansion has one entry within the bound of its minimum takes that entry (every other point
    is then farther in the explicit distance too); the few rows with several entries in the
    bound take the explicit minimum over those entries (lowest index among ties). It reads the
    host once per block. ``search="numba"`` (CPU tensors only) computes every explicit distance
    in a compiled loop (:mod:`glissando.ops.nearest_cpu`): exact, ties to the lowest index,
    no candidates. ``"auto"`` is ``"numba"`` for float32 / float64 CPU tensors where numba
    imports and ``"topk"`` otherwise: on the demo's clouds (B = 32, N = 512, AVX2 CPU,
    2026-12-22) the compiled search took 8.0 ms for both directions against the top-4 search's
    65.9 ms (docs/ops.md), and the bound search measured
    2.1-2.6x slower than the top-4 one (docs/results.md, "Demo training step on the CPU").
    """
    if search == "auto":
        compiled = x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)
        search = "numba" if compiled and nearest_cpu.available() else "topk"
    if search not in NEAREST_SEARCHES:
        raise ValueError(f"search must be auto or one of {NEAREST_SEARCHES}, got {search!r}")
    if search == "numba":
        if x.device.type != "cpu" or y.device.type != "cpu":
            raise ValueError(f"search='numba' runs on CPU tensors, got {x.device} and {y.device}")
        if not nearest_cpu.available():
            raise ValueError("search='numba' needs numba, which does not import here")
        return nearest_cpu.nearest_indices_cpu(x, y)
    batch, num_x, _ = x.shape
    num_y = y.shape[1]
    num_cand = min(_CANDIDATES, num_y)
    # The expansion loses precision far from the origin: centre both clouds on y's centroid
    # for it (distances are translation invariant; the exact re-check uses the raw inputs).
    centroid = y.mean(dim=1, keepdim=True)
    y_centred = y - centroid
    y_sq = (y_centred * y_centred).sum(-1)  # (B, M)
    y_centred_t = y_centred.transpose(1, 2).contiguous()
    # max |y_c| and max |y| per cloud, for the rounding bound of search="bound".
    y_radius = (y_sq.amax(1).sqrt(), y.norm(dim=-1).amax(1)) if search == "bound" else None
    out = torch.empty((batch, num_x), dtype=torch.int64, device=x.device)
    rows = max(1, block_elements // max(1, batch * num_y))
    for lo in range(0, num_x, rows):
        xb = x[:, lo : lo + rows]  # (B, r, 3)
        xb_centred = xb - centroid
        approx = torch.baddbmm(y_sq[:, None, :], xb_centred, y_centred_t, alpha=-2.0)
        if search == "bound":
            out[:, lo : lo + rows] = _bounded_nearest(xb, xb_centred, y, approx, y_radius)
            continue
        cand = approx.topk(num_cand, dim=-1, largest=False, sorted=False).indices  # (B, r, c)
        cand = cand.sort(dim=-1).values  # lowest index first, so ties resolve like torch.min
        y_cand = torch.gather(
            y[:, None].expand(-1, xb.shape[1], -1, -1),
            2,
            cand[..., None].expand(-1, -1, -1, 3),
        )  # (B, r, c, 3)
        exact = ((xb[:, :, None, :] - y_cand) ** 2).sum(-1)  # (B, r, c)
        best = exact.argmin(dim=-1, keepdim=True)  # first minimum = lowest index among ties
        out[:, lo : lo + rows] = torch.gather(cand, 2, best)[..., 0]
    return out


def _bounded_nearest(xb, xb_centred, y, approx, y_radius) -> torch.Tensor:
    """``nearest_neighbor_indices(search="bound")`` for one block: (B, r) indices into y."""
    eps = torch.finfo(approx.dtype).eps
    radius_centred, radius = y_radius
    scale = (xb_centred.norm(dim=-1) + radius_centred[:, None]) ** 2
    scale = scale + (xb.norm(dim=-1) + radius[:, None]) ** 2
    bound = _BOUND_FACTOR * eps * scale  # (B, r)
    best, index = approx.min(dim=-1)  # (B, r)
    within = approx <= (best + bound)[..., None]  # (B, r, M)
    several = within.sum(dim=-1) > 1
    if bool(several.any()):
        b, r = several.nonzero(as_tuple=True)
        exact = ((xb[b, r][:, None, :] - y[b]) ** 2).sum(-1)  # (A, M)
        exact = exact.masked_fill(~within[b, r], float("inf"))
        index[b, r] = exact.argmin(dim=-1)  # first minimum = lowest index among ties
    return index


def _gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """points (B, M, 3), index (B, N) -> (B, N, 3)."""
    return torch.gather(points, 1, index[..., None].expand(-1, -1, points.shape[-1]))


def chamfer_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared-distance Chamfer, mean per direction, two directions summed (module docstring).

    Args:
        x: (B, N, 3) float tensor.
        y: (B, M, 3) float tensor, same dtype and device; M may differ from N.

    Returns:
        (B,) Chamfer distance per cloud pair in squared input units, differentiable w.r.t. ``x``
        and ``y``. Peak extra memory is one 16 MB distance block plus O(B (N + M)), so 10,000-point
        clouds take tens of MB (the full matrix would take B * N * M * 4 bytes and 3x that for
        the naive twin's autograd graph).
    """
    _check(x, y)
    idx_xy = nearest_neighbor_indices(x.detach(), y.detach())  # (B, N) into y
    idx_yx = nearest_neighbor_indices(y.detach(), x.detach())  # (B, M) into x
    d_xy = ((x - _gather_points(y, idx_xy)) ** 2).sum(-1)  # (B, N)
    d_yx = ((y - _gather_points(x, idx_yx)) ** 2).sum(-1)  # (B, M)
    return d_xy.mean(dim=1) + d_yx.mean(dim=1)


def chamfer_distance_naive(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Reference twin of :func:`chamfer_distance`: full (B, N, M) matrix, autograd through min."""
    _check(x, y)
    d = ((x[:, :, None, :] - y[:, None, :, :]) ** 2).sum(-1)  # (B, N, M)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)
