"""Depth back-projection and Umeyama similarity alignment, plain and RANSAC (conventions:
:mod:`glissando.geometry`).
"""

from __future__ import annotations

import numpy as np

from glissando.geometry.arrays import as_float_array

# --------------------------------------------------------------------------------------------------
# depth


def backproject_depth(depth_m, K, mask=None):
    """Back-project a depth map into camera-frame points.

    Args:
        depth_m: ``(H, W)`` depth in metres (z, not ray length); ``<= 0`` or non-finite = invalid.
        K: ``(3, 3)`` intrinsics of that image.
        mask: optional ``(H, W)`` boolean (nonzero = keep).
    Returns:
        ``points (M, 3)`` float64 camera coordinates of the valid pixels in row-major order, and
        ``pixels (M, 2)`` int64 ``(u, v)`` = (column, row) of each (``image[v, u]`` is its colour).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got shape {depth.shape}")
    K = as_float_array(K, "K").astype(np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth.shape:
            raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
        valid &= mask.astype(bool)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols]
    homog = np.stack([cols, rows, np.ones_like(cols)], -1).astype(np.float64)
    rays = np.linalg.solve(K, homog.T).T  # K^-1 [u, v, 1]: z = 1 rays (general K, skew allowed)
    points = rays * (z / rays[:, 2])[:, None]
    return points, np.stack([cols, rows], -1).astype(np.int64)


# --------------------------------------------------------------------------------------------------
# Umeyama similarity alignment

_DEGENERATE_RATIO = 1e-9


def _umeyama_batch(src: np.ndarray, dst: np.ndarray, with_scale: bool):
    """Batched Umeyama on ``(B, n, 3)`` float64. Returns ``s (B,), R (B,3,3), t (B,3), ok (B,)``.

    ``ok`` is False where the fit is not unique: zero source or target variance, or a
    cross-covariance of rank < 2 (collinear points).
    """
    mu_s = src.mean(axis=1)
    mu_d = dst.mean(axis=1)
    src_c = src - mu_s[:, None]
    dst_c = dst - mu_d[:, None]
    n = src.shape[1]
    cov = np.einsum("bni,bnj->bij", dst_c, src_c) / n  # target x source cross-covariance
    U, D, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign[sign == 0] = 1.0
    S = np.ones((src.shape[0], 3))
    S[:, 2] = sign  # reflection fix
    R = np.einsum("bij,bj,bjk->bik", U, S, Vt)
    var_s = (src_c**2).sum(axis=2).mean(axis=1)
    var_d = (dst_c**2).sum(axis=2).mean(axis=1)
    scale_ref = np.sqrt(np.maximum(var_s * var_d, 0.0))
    ok = (var_s > 0) & (var_d > 0) & (D[:, 1] > _DEGENERATE_RATIO * np.maximum(scale_ref, 1e-300))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (D * S).sum(axis=1) / var_s if with_scale else np.ones(src.shape[0])
    t = mu_d - s[:, None] * np.einsum("bij,bj->bi", R, mu_s)
    return s, R, t, ok


def _check_pairs(src, dst) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("src and dst must be finite (found NaN or inf)")
    return src, dst


def umeyama(src, dst, with_scale: bool = True):
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), numpy float64.

    Centre both sets; SVD of the cross-covariance ``U D V^T``; reflection fix
    ``S = diag(1, 1, sign(det U det V))``; ``R = U S V^T``; ``s = trace(D S) / var(src)`` (the mean
    squared distance of src to its centroid); ``t = mean(dst) - s R mean(src)``.

    Args:
        src, dst: ``(N, 3)`` corresponding points (e.g. NOCS ``coord - 0.5`` and back-projected
            depth in metres).
        with_scale: fit ``s``; otherwise ``s = 1`` (rigid).
    Returns:
        ``(s: float, R (3, 3), t (3,))``.
    Raises:
        ValueError: fewer than 3 points, NaN/inf, zero variance, or collinear points (the rotation
        about the line is then undetermined).
    """
    src, dst = _check_pairs(src, dst)
    if src.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {src.shape[0]}")
    s, R, t, ok = _umeyama_batch(src[None], dst[None], with_scale)
    if not ok[0]:
        raise ValueError(
            "umeyama: degenerate input (zero variance or collinear points): the similarity "
            "transform is not unique"
        )
    return float(s[0]), R[0], t[0]


def umeyama_ransac(
    src,
    dst,
    threshold: float,
    iterations: int = 500,
    seed: int = 0,
    with_scale: bool = True,
):
    """Robust Umeyama: RANSAC over minimal samples of 4 pairs, then a refit on the inliers.

    Each iteration fits :func:`umeyama` to 4 random distinct pairs (a numpy ``Generator`` seeded
    by ``seed``, so results are reproducible); a pair is an inlier when
    ``||s R src + t - dst|| <= threshold``. The hypothesis with most inliers (ties: lower summed
    inlier residual) is refitted on its inliers, and the inlier set is recomputed with the refit
    (refitting until the set stops changing, at most 10 times).

    Args:
        src, dst: ``(N, 3)``, N >= 4.
        threshold: inlier distance in ``dst`` units (metres for depth points), ``> 0``.
        iterations: number of minimal samples (>= 1).
        seed: random seed.
        with_scale: fit the scale.
    Returns:
        ``(s, R (3, 3), t (3,), inlier_mask (N,) bool)``.
    Raises:
        ValueError: bad shapes, N < 4, or no non-degenerate hypothesis with >= 3 inliers.
    """
    src, dst = _check_pairs(src, dst)
    n = src.shape[0]
    if n < 4:
        raise ValueError(f"umeyama_ransac needs at least 4 point pairs, got {n}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 (target units), got {threshold}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    rng = np.random.default_rng(seed)
    best_count, best_cost, best_mask = -1, np.inf, None
    chunk = 256
    for start in range(0, iterations, chunk):
        b = min(chunk, iterations - start)
        idx = _four_distinct(rng, b, n)
        s, R, t, ok = _umeyama_batch(src[idx], dst[idx], with_scale)
        pred = s[:, None, None] * np.einsum("bij,nj->bni", R, src) + t[:, None, :]
        resid = np.linalg.norm(pred - dst[None], axis=2)  # (b, n)
        inl = (resid <= threshold) & ok[:, None]
        count = inl.sum(axis=1)
        cost = np.where(inl, resid, 0.0).sum(axis=1)
        for k in np.flatnonzero(ok):
            if count[k] > best_count or (count[k] == best_count and cost[k] < best_cost):
                best_count, best_cost, best_mask = int(count[k]), float(cost[k]), inl[k]
    if best_mask is None or best_count < 3:
        raise ValueError(
            f"umeyama_ransac: no non-degenerate hypothesis with >= 3 inliers at threshold "
            f"{threshold} (best: {max(best_count, 0)} of {n})"
        )
    mask, result = best_mask, None
    for _ in range(10):
        try:
            result = umeyama(src[mask], dst[mask], with_scale)
        except ValueError:
            break
        s1, R1, t1 = result
        new_mask = np.linalg.norm(s1 * src @ R1.T + t1 - dst, axis=1) <= threshold
        if new_mask.sum() < 3 or np.array_equal(new_mask, mask):
            break
        mask = new_mask
    if result is None:
        raise ValueError("umeyama_ransac: the inliers of the best hypothesis are degenerate")
    s1, R1, t1 = result
    final_mask = np.linalg.norm(s1 * src @ R1.T + t1 - dst, axis=1) <= threshold
    return s1, R1, t1, final_mask


def _four_distinct(rng: np.random.Generator, b: int, n: int) -> np.ndarray:
    """``(b, 4)`` indices, distinct within each row, uniform over ordered 4-subsets of ``n``."""
    idx = np.empty((b, 4), dtype=np.int64)
    # Sequential draw without replacement: draw from n - k values and skip the earlier picks.
    for k in range(4):
        r = rng.integers(0, n - k, size=b)
        prev = np.sort(idx[:, :k], axis=1)
        for j in range(k):
            r = r + (r >= prev[:, j])
        idx[:, k] = r
    return idx
