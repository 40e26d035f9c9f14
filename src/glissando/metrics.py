"""Per-object metrics: Chamfer x1000, APP, rotation / translation errors and degree-cm accuracy,
and the Pix3D Chamfer protocol (the oriented-box 3D IoU and the NOCS mAP over per-image results:
:mod:`glissando.evaluation.nocs_map`).

All functions take numpy arrays (or anything ``np.asarray`` accepts) in float64 and return Python
floats (numpy arrays for batched input). Units: points and translations in metres unless stated,
rotation errors in degrees, translation errors in centimetres. ``docs/metrics.md`` defines every
metric and how it differs from the official NOCS evaluation code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "app",
    "app_distances",
    "chamfer_x1000",
    "degree_cm_accuracy",
    "diameter",
    "pix3d_chamfer",
    "pix3d_normalize",
    "pose_accuracy",
    "rotation_error_deg",
    "translation_error_cm",
]


def _points(x, name: str, batched_ok: bool = False) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    ok = arr.ndim == 2 or (batched_ok and arr.ndim == 3)
    if not ok or arr.shape[-1] != 3:
        want = "(N, 3) or (B, N, 3)" if batched_ok else "(N, 3)"
        raise ValueError(f"{name} must be {want}, got shape {arr.shape}")
    if arr.shape[-2] == 0:
        raise ValueError(f"{name} is empty (no points)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _nn_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Euclidean distance from each query point ``(N, 3)`` to its nearest reference point."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(reference).query(query, k=1)
    return dist


# --------------------------------------------------------------------------------------------------
# shape metrics


def chamfer_x1000(pc1, pc2):
    """Chamfer distance x1000: squared nearest-neighbour distances, mean per direction, summed.

    ``CD = mean_{x in pc1} min_y ||x - y||^2 + mean_{y in pc2} min_x ||x - y||^2``, times 1000
    (docs/formats.md 4: the PyTorch3D / SPD convention). On NOCS-normalised shapes (diagonal 1).

    Args:
        pc1: ``(N, 3)`` or ``(B, N, 3)``; pc2: ``(M, 3)`` or ``(B, M, 3)``.
    Returns:
        float, or ``(B,)`` array for batched input.
    """
    a = _points(pc1, "pc1", batched_ok=True)
    b = _points(pc2, "pc2", batched_ok=True)
    if a.ndim != b.ndim or (a.ndim == 3 and a.shape[0] != b.shape[0]):
        raise ValueError(f"pc1 and pc2 must both be unbatched or share B: {a.shape} vs {b.shape}")
    if a.ndim == 3:
        return np.array([chamfer_x1000(x, y) for x, y in zip(a, b)])
    d_ab = _nn_distances(a, b)
    d_ba = _nn_distances(b, a)
    return float(1000.0 * (np.mean(d_ab**2) + np.mean(d_ba**2)))


def diameter(points) -> float:
    """Largest distance between two points of ``(N, 3)`` (exact).

    The farthest pair lies on the convex hull, so only hull vertices are compared; flat or tiny
    inputs (no 3-D hull) fall back to comparing all pairs (in blocks).
    """
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    pts = _points(points, "points")
    candidates = pts
    if len(pts) > 16:
        try:
            candidates = pts[ConvexHull(pts).vertices]
        except Exception:  # QhullError for coplanar / collinear input: use all points
            candidates = pts
    if len(candidates) < 2:
        return 0.0
    if len(candidates) <= 4096:
        return float(pdist(candidates).max())
    best = 0.0
    for start in range(0, len(candidates), 1024):
        block = candidates[start : start + 1024]
        d2 = ((block[:, None, :] - candidates[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return math.sqrt(best)


def app_distances(pc_gt, pc_pred) -> tuple[float, float, float, float]:
    """The four quantities of APP (docs/formats.md 1.8), metres.

    Returns ``(m1, m2, d_gt, d_pred)``: ``m1`` = mean over ``pc_gt`` of the distance to the nearest
    point of ``pc_pred``, ``m2`` the reverse, and the two diameters.
    """
    gt = _points(pc_gt, "pc_gt")
    pred = _points(pc_pred, "pc_pred")
    m1 = float(np.mean(_nn_distances(gt, pred)))
    m2 = float(np.mean(_nn_distances(pred, gt)))
    return m1, m2, diameter(gt), diameter(pred)


def app(pc_gt, pc_pred, alpha: float = 0.2) -> float:
    """APP_alpha (Average distance of Predicted Point sets, from CPS; docs/formats.md 1.8): 1 or 0.

    ``1`` iff ``m1 <= alpha * d(pc_gt)`` and ``m2 <= alpha * d(pc_pred)`` (see
    :func:`app_distances`; non-squared Euclidean distances, d = diameter).

    Args:
        pc_gt: ``(N, 3)`` ground-truth shape under the ground-truth pose (camera metres).
        pc_pred: ``(M, 3)`` predicted shape under the predicted pose.
        alpha: relative threshold (the paper uses 0.2 and 0.5).
    """
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    m1, m2, d_gt, d_pred = app_distances(pc_gt, pc_pred)
    return float(m1 <= alpha * d_gt and m2 <= alpha * d_pred)


def pix3d_normalize(points) -> np.ndarray:
    """Centre ``(N, 3)`` points on their bounding-box centre and scale the longest side to 2."""
    pts = _points(points, "points")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    longest = float((hi - lo).max())
    if not longest > 0:
        raise ValueError("points have zero extent: cannot normalise")
    return (pts - (lo + hi) / 2) * (2.0 / longest)


def pix3d_chamfer(pred_points, gt_points) -> float:
    """Pix3D Chamfer protocol comparable to Total3D / AtlasNet / TMN (docs/formats.md 2, end).

    Each cloud is normalised on its own (bbox centre at the origin, longest bbox side 2), then
    :func:`chamfer_x1000` (squared, mean per direction, summed, x1000). The protocol samples
    10,000 area-weighted surface points per mesh; sampling is the data module's job.
    """
    return chamfer_x1000(pix3d_normalize(pred_points), pix3d_normalize(gt_points))


# --------------------------------------------------------------------------------------------------
# pose errors


def _normalized_rotation(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must be (..., 3, 3), got shape {R.shape}")
    det = np.linalg.det(R)
    if np.any(~(det > 0)):
        raise ValueError(f"rotation must have det > 0 (a scaled rotation), got det {det}")
    return R / np.cbrt(det)[..., None, None]


def rotation_error_deg(R1, R2, symmetric=False, clip: bool = True):
    """Rotation error in degrees (docs/formats.md 1.7).

    Both inputs are normalised by ``cbrt(det)`` first (so the 3x3 block of an sRT is accepted).
    Not symmetric: ``arccos((trace(R1 R2^T) - 1) / 2)``. Symmetric about y: the angle between the
    rotated y axes ``R1[:, 1]`` and ``R2[:, 1]`` (rotation about the object's y axis is ignored).

    Args:
        R1, R2: ``(3, 3)`` or ``(..., 3, 3)``.
        symmetric: bool or ``(...)`` bool array.
        clip: clip the cosine to [-1, 1] (default). ``False`` reproduces the official code, where
            rounding can push the cosine past 1 and give NaN.
    Returns:
        float, or an array of the batch shape.
    """
    A, B = _normalized_rotation(R1), _normalized_rotation(R2)
    full = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0  # trace(A B^T)
    ya, yb = A[..., :, 1], B[..., :, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        sym = np.einsum("...i,...i->...", ya, yb) / (
            np.linalg.norm(ya, axis=-1) * np.linalg.norm(yb, axis=-1)
        )
    cos = np.where(np.asarray(symmetric, dtype=bool), sym, full)
    if clip:
        cos = np.clip(cos, -1.0, 1.0)
    with np.errstate(invalid="ignore"):
        out = np.degrees(np.arccos(cos))
    return float(out) if out.ndim == 0 else out


def translation_error_cm(t1, t2):
    """``100 * ||t1 - t2||``: translations ``(3,)`` or ``(..., 3)`` in metres -> centimetres."""
    a, b = np.asarray(t1, dtype=np.float64), np.asarray(t2, dtype=np.float64)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"translations must be (..., 3), got {a.shape} and {b.shape}")
    out = 100.0 * np.linalg.norm(a - b, axis=-1)
    return float(out) if out.ndim == 0 else out


def pose_accuracy(rot_err_deg, trans_err_cm, deg: float = 10.0, cm: float = 10.0) -> float:
    """Fraction of samples with rotation error ``< deg`` and translation error ``< cm`` (the
    Glissando paper's per-crop accuracy; strict inequalities). NaN errors count as failures."""
    r = np.asarray(rot_err_deg, dtype=np.float64).reshape(-1)
    t = np.asarray(trans_err_cm, dtype=np.float64).reshape(-1)
    if r.shape != t.shape:
        raise ValueError(f"rot_err_deg and trans_err_cm differ in length: {r.shape} vs {t.shape}")
    if r.size == 0:
        raise ValueError("pose_accuracy of zero samples")
    return float(np.mean((r < deg) & (t < cm)))


def degree_cm_accuracy(
    rot_err_deg,
    trans_err_cm,
    pairs: Sequence[tuple[float, float]] = ((5, 2), (5, 5), (10, 2), (10, 5), (10, 10)),
) -> dict[str, float]:
    """:func:`pose_accuracy` at several ``(deg, cm)`` pairs: ``{"5deg2cm": fraction, ...}``."""
    return {f"{d:g}deg{c:g}cm": pose_accuracy(rot_err_deg, trans_err_cm, d, c) for d, c in pairs}
