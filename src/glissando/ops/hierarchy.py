"""The PointNet++ index hierarchy: per set-abstraction level, FPS centres and ball-query groups.

The indices depend only on xyz, so DataLoader workers compute them on the CPU from numpy clouds
(``fpsample`` + ``scipy.spatial.cKDTree``) and the model recomputes them in torch only when given
none. Both paths give identical indices (same float32 arithmetic, see ``sampling``).

Convention (docs/internals.md): level 0 is the input cloud. Level i (i = 1..L, list entry i-1)
samples ``npoints[i-1]`` centres from level i-1's points by FPS starting at index ``start``, then
ball-queries level i-1's points around those centres with ``radii[i-1]`` and ``nsamples[i-1]``.
Both index arrays of a level index **level i-1's points**; level i's points are
``points_{i-1}[fps_i]``.
"""

from __future__ import annotations

import numpy as np
import torch

from glissando.ops.sampling import (
    _ball_query_numpy,
    _fps_numpy,
    ball_query,
    farthest_point_sample,
)

__all__ = ["build_point_hierarchy"]


def _check_levels(
    num_points: int, npoints: list[int], radii: list[float], nsamples: list[int], start: int
) -> None:
    if not (len(npoints) == len(radii) == len(nsamples)):
        raise ValueError(
            "npoints, radii and nsamples must have one entry per level, got lengths "
            f"{len(npoints)}, {len(radii)} and {len(nsamples)}"
        )
    if len(npoints) == 0:
        raise ValueError("the hierarchy needs at least one level (npoints is empty)")
    previous = num_points
    for level, (n, r, k) in enumerate(zip(npoints, radii, nsamples), start=1):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= previous:
            raise ValueError(
                f"npoints[{level - 1}]={n!r}: level {level} must sample between 1 and the "
                f"{previous} points of level {level - 1}"
            )
        if not (float(r) > 0 and np.isfinite(float(r))):
            raise ValueError(f"radii[{level - 1}]={r!r} must be a positive finite radius")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"nsamples[{level - 1}]={k!r} must be a positive integer")
        if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
            raise ValueError(f"start must be an integer point index, got {start!r}")
        if not 0 <= int(start) < previous:
            raise ValueError(
                f"start={start} is out of range for the {previous} points of level {level - 1}"
            )
        previous = int(n)


def build_point_hierarchy(
    xyz: np.ndarray | torch.Tensor,
    npoints: list[int],
    radii: list[float],
    nsamples: list[int],
    start: int = 0,
) -> dict[str, list]:
    """FPS and ball-query indices for every set-abstraction level (module docstring).

    Args:
        xyz: (B, N, 3) or (N, 3) cloud, numpy (CPU fast path; for DataLoader workers) or torch
            (``farthest_point_sample`` / ``ball_query``: fpsample/cKDTree for CPU tensors, the
            torch twins on GPU).
        npoints: centres per level, each <= the previous level's point count.
        radii: ball-query radius per level (units of xyz).
        nsamples: group size per level.
        start: FPS start index at every level.

    Returns:
        ``{"fps": [(B, n_i)], "group": [(B, n_i, k_i)]}`` int64, numpy for numpy input and torch
        (on xyz's device) for torch input; without the leading B when xyz is (N, 3).
    """
    is_torch = isinstance(xyz, torch.Tensor)
    if not is_torch and not isinstance(xyz, np.ndarray):
        raise TypeError(f"xyz must be a numpy array or torch tensor, got {type(xyz)}")
    if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must have shape (N, 3) or (B, N, 3), got {tuple(xyz.shape)}")
    unbatched = xyz.ndim == 2
    _check_levels(xyz.shape[-2], list(npoints), list(radii), list(nsamples), start)
    fps_levels: list = []
    group_levels: list = []
    if is_torch:
        points = (xyz[None] if unbatched else xyz).detach()
        for n, r, k in zip(npoints, radii, nsamples):
            fps = farthest_point_sample(points, int(n), start)
            centers = torch.gather(points, 1, fps[..., None].expand(-1, -1, 3))
            group = ball_query(points, centers, float(r), int(k))
            fps_levels.append(fps[0] if unbatched else fps)
            group_levels.append(group[0] if unbatched else group)
            points = centers
    else:
        points = np.asarray(xyz[None] if unbatched else xyz, dtype=np.float32)
        if not np.isfinite(points).all():
            raise ValueError(f"xyz contains {int((~np.isfinite(points)).sum())} non-finite values")
        for n, r, k in zip(npoints, radii, nsamples):
            fps = _fps_numpy(points, int(n), int(start))
            centers = np.take_along_axis(points, fps[..., None], axis=1)
            group = _ball_query_numpy(points, centers, float(r), int(k))
            fps_levels.append(fps[0] if unbatched else fps)
            group_levels.append(group[0] if unbatched else group)
            points = centers
    return {"fps": fps_levels, "group": group_levels}
