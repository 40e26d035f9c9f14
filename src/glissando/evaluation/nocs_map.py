"""The NOCS mAP over per-image results (the official results-pickle layout of
:mod:`glissando.evaluation.results`, docs/formats.md 1.5): oriented-box 3D IoU (the legacy NOCS
IoU of the published numbers and the exact one), VOC average precision, the official greedy
matching and :func:`nocs_map` (docs/metrics.md).

Inputs are numpy arrays (or anything ``np.asarray`` accepts) in float64; results are Python floats.
Conventions: sRT matrices are 4x4 ``[[s R, t], [0, 0, 0, 1]]`` mapping NOCS canonical coordinates
(``coord - 0.5``) to camera metres; box extents (``scales``) are the normalised extents of the
canonical shape (diagonal 1 for a tight NOCS box), so the metric box is ``s * extents``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from glissando.categories import NOCS_CATEGORIES, NOCS_SYMMETRIC, rotation_symmetric
from glissando.metrics import rotation_error_deg, translation_error_cm

__all__ = [
    "TIE_ORDERS",
    "box_corners",
    "iou_3d",
    "iou_3d_legacy",
    "nocs_map",
    "official_descending_order",
    "voc_ap",
]


# --------------------------------------------------------------------------------------------------
# 3D IoU

#: Corner signs of a box, ``(8, 3)``; the order is shared by both boxes of the legacy IoU.
_CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64
)
#: The 12 edges of a box as index pairs into ``_CORNER_SIGNS`` (corners differing in one sign).
_BOX_EDGES = [
    (i, j)
    for i in range(8)
    for j in range(i + 1, 8)
    if np.count_nonzero(_CORNER_SIGNS[i] != _CORNER_SIGNS[j]) == 1
]


def _check_srt(RT, name: str) -> np.ndarray:
    RT = np.asarray(RT, dtype=np.float64)
    if RT.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 sRT matrix, got shape {RT.shape}")
    if not np.all(np.isfinite(RT)):
        raise ValueError(f"{name} contains NaN or inf")
    return RT


def _check_scales(scales, name: str) -> np.ndarray:
    s = np.asarray(scales, dtype=np.float64).reshape(-1)
    if s.shape != (3,) or not np.all(s > 0):
        raise ValueError(f"{name} must be 3 positive extents, got {np.asarray(scales).tolist()}")
    return s


def box_corners(RT, scales) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of the box of extents ``scales`` centred at the canonical origin,
    mapped by the 4x4 ``RT``."""
    RT = _check_srt(RT, "RT")
    local = _CORNER_SIGNS * (_check_scales(scales, "scales") / 2)
    return local @ RT[:3, :3].T + RT[:3, 3]


def _y_rotation_4x4(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], dtype=np.float64)


_SYMMETRIC_STEPS = 20


def _legacy_iou_batch(RT_1s: np.ndarray, RT_2: np.ndarray, scales_1, scales_2) -> np.ndarray:
    """Legacy IoU of each of ``RT_1s (K, 4, 4)`` against ``RT_2`` -> ``(K,)`` (NaN for 0 / 0)."""
    # The official code holds corners as a (3, 8) array and takes min / max over axis 0, i.e. over
    # x, y, z of each corner instead of over the corners: 8 per-corner "extents" whose product
    # stands in for a volume. Reproduced deliberately; see docs/metrics.md.
    local_1 = _CORNER_SIGNS * (_check_scales(scales_1, "scales_1") / 2)
    local_2 = _CORNER_SIGNS * (_check_scales(scales_2, "scales_2") / 2)
    c1 = np.einsum("kij,nj->kni", RT_1s[:, :3, :3], local_1) + RT_1s[:, None, :3, 3]  # (K, 8, 3)
    c2 = local_2 @ RT_2[:3, :3].T + RT_2[:3, 3]  # (8, 3)
    max1, min1 = c1.max(axis=2), c1.min(axis=2)  # (K, 8): over x, y, z of each corner
    max2, min2 = c2.max(axis=1), c2.min(axis=1)
    diff = np.minimum(max1, max2) - np.maximum(min1, min2)
    inter = np.where(diff.min(axis=1) < 0, 0.0, np.prod(diff, axis=1))
    union = np.prod(max1 - min1, axis=1) + np.prod(max2 - min2) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return inter / union


def _y_rotations_4x4() -> np.ndarray:
    return np.stack(
        [_y_rotation_4x4(2 * math.pi * i / _SYMMETRIC_STEPS) for i in range(_SYMMETRIC_STEPS)]
    )


def iou_3d_legacy(RT_1, RT_2, scales_1, scales_2, symmetric: bool = False) -> float:
    """The official NOCS evaluation's "3D IoU", reproduced with its quirk (docs/formats.md 1.7).

    Not a geometric IoU: per corner, min and max are taken over x, y, z, and the 8 resulting
    intervals are multiplied. Two identical boxes give 1.0 unless a corner has equal x, y and z
    (then 0 / 0 = NaN, e.g. a cube at the origin); a 0.1 m shift along x of an axis-aligned
    0.3 x 0.5 x 0.3 box at the origin gives 0.289 (the exact IoU is 0.5). The value depends on
    where the boxes are, not only on their relative pose. Published RGB numbers use it; use
    :func:`iou_3d` for a correct value.

    Args:
        RT_1, RT_2: 4x4 sRT matrices (``RT_1`` is the prediction in :func:`nocs_map`).
        scales_1, scales_2: ``(3,)`` normalised extents.
        symmetric: max over 20 rotations of box 1 about its own y axis by ``2 pi i / 20``, with
            Python ``max`` semantics starting from 0 as in the official code (NaN steps are
            ignored there).
    Returns:
        float; NaN where the official code divides 0 by 0 (non-symmetric only).
    """
    RT_1, RT_2 = _check_srt(RT_1, "RT_1"), _check_srt(RT_2, "RT_2")
    if not symmetric:
        return float(_legacy_iou_batch(RT_1[None], RT_2, scales_1, scales_2)[0])
    values = _legacy_iou_batch(RT_1 @ _y_rotations_4x4(), RT_2, scales_1, scales_2)
    # Official: best = 0; best = max(best, v) per step -- a NaN v never replaces best.
    finite = values[~np.isnan(values)]
    return float(max(0.0, finite.max())) if finite.size else 0.0


def _box_halfspaces(RT, scales):
    """A (possibly sheared) box as ``(M_inv (3, 3), centre (3,))``: inside iff
    ``|M_inv (x - centre)|_inf <= 1``; and its corners ``(8, 3)`` and volume."""
    half = _check_scales(scales, "scales") / 2
    M = RT[:3, :3] * half[None, :]  # columns: the box's half-edge vectors
    det = float(np.linalg.det(M))
    if not abs(det) > 0:
        raise ValueError("box is degenerate (zero volume)")
    return np.linalg.inv(M), RT[:3, 3], box_corners(RT, scales), 8.0 * abs(det)


def _inside(points: np.ndarray, M_inv: np.ndarray, centre: np.ndarray, tol: float) -> np.ndarray:
    return np.abs((points - centre) @ M_inv.T).max(axis=1) <= 1.0 + tol


def _edge_plane_points(corners: np.ndarray, M_inv: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Intersections of the 12 edges of one box with the 6 face planes of the other."""
    p = corners[[i for i, _ in _BOX_EDGES]]
    q = corners[[j for _, j in _BOX_EDGES]]
    fp = (p - centre) @ M_inv.T  # (12, 3) face coordinates of the edge ends
    fq = (q - centre) @ M_inv.T
    out = []
    for level in (-1.0, 1.0):
        denom = fq - fp
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (level - fp) / denom  # (12, 3): edge parameter where coordinate k equals level
        ok = np.isfinite(lam) & (lam >= 0) & (lam <= 1)
        e, k = np.nonzero(ok)
        out.append(p[e] + lam[e, k][:, None] * (q[e] - p[e]))
    return np.concatenate(out, axis=0)


def _intersection_volume(RT_1, scales_1, RT_2, scales_2) -> tuple[float, float, float]:
    from scipy.spatial import ConvexHull

    Mi1, c1, k1, v1 = _box_halfspaces(RT_1, scales_1)
    Mi2, c2, k2, v2 = _box_halfspaces(RT_2, scales_2)
    # Every vertex of the intersection of two convex polytopes is a vertex of one inside the
    # other, or an edge of one crossing a face of the other; all candidates lie in both, so the
    # hull of the candidates is the intersection.
    cand = np.concatenate(
        [k1, k2, _edge_plane_points(k1, Mi2, c2), _edge_plane_points(k2, Mi1, c1)], axis=0
    )
    tol = 1e-9
    cand = cand[_inside(cand, Mi1, c1, tol) & _inside(cand, Mi2, c2, tol)]
    if len(cand) < 4:
        return 0.0, v1, v2
    centred = cand - cand.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[2] <= 1e-12 * max(sv[0], 1e-300):
        return 0.0, v1, v2  # touching boxes: the intersection is flat
    try:
        inter = float(ConvexHull(cand).volume)
    except Exception:  # QhullError on numerically flat sets
        return 0.0, v1, v2
    return min(inter, v1, v2), v1, v2


def _circumradius(RT, scales) -> float:
    return float(np.linalg.norm(box_corners(RT, scales) - RT[:3, 3], axis=1).max())


def _exact_iou_once(RT_1, RT_2, scales_1, scales_2) -> float:
    inter, v1, v2 = _intersection_volume(RT_1, scales_1, RT_2, scales_2)
    return inter / (v1 + v2 - inter)


def iou_3d(RT_1, RT_2, scales_1, scales_2, symmetric: bool = False) -> float:
    """Exact IoU of two oriented 3-D boxes (volume of the intersection polytope / union).

    The box of extents ``scales`` (centred at the canonical origin) is mapped by the 4x4 ``RT``
    (any invertible affine block works: sheared boxes are parallelepipeds). The intersection is
    the convex hull of the corners of each box inside the other and the crossings of each box's
    edges with the other's faces (scipy ConvexHull volume).

    Args:
        RT_1, RT_2: 4x4 sRT matrices (``RT_1`` is the prediction in :func:`nocs_map`).
        scales_1, scales_2: ``(3,)`` extents (canonical units; the sRT's scale makes them metric).
        symmetric: max over 20 rotations of box 1 about its own y axis (``2 pi i / 20``).
    Returns:
        IoU in [0, 1].
    """
    RT_1, RT_2 = _check_srt(RT_1, "RT_1"), _check_srt(RT_2, "RT_2")
    # Boxes whose circumscribed spheres are apart do not overlap (the sphere of box 1 is also
    # unchanged by the symmetric rotations about its centre): skip the hull.
    gap = np.linalg.norm(RT_1[:3, 3] - RT_2[:3, 3])
    if gap > _circumradius(RT_1, scales_1) + _circumradius(RT_2, scales_2):
        return 0.0
    if not symmetric:
        return _exact_iou_once(RT_1, RT_2, scales_1, scales_2)
    return max(
        _exact_iou_once(
            RT_1 @ _y_rotation_4x4(2 * math.pi * i / _SYMMETRIC_STEPS), RT_2, scales_1, scales_2
        )
        for i in range(_SYMMETRIC_STEPS)
    )


# --------------------------------------------------------------------------------------------------
# average precision and the NOCS evaluation

#: The orders of equal values that :func:`nocs_map` and :func:`voc_ap` know (``tie_order``):
#: ``"official"`` (:func:`official_descending_order`, the default) and ``"stable"`` (ties in input
#: order, this module's rule before it followed the official code; kept to compare with results
#: computed that way).
TIE_ORDERS = ("official", "stable")


def official_descending_order(values) -> np.ndarray:
    """Indices ``(n,)`` that order ``values (n,)`` by descending value, ties in **reverse input
    order** (NaN first): the order of the official NOCS evaluation's ``np.argsort(v)[::-1]``.

    The official code orders a class's predictions by score this way in its per-image matching
    (``compute_3d_matches``) and again, pooled over all images, in its AP
    (``compute_ap_from_matches_scores``); it orders one prediction's ground-truth candidates by
    IoU the same way. Ties are not rare: with ground-truth masks every score is 1, so which of
    two equal scores comes first decides both which prediction takes a ground truth and where the
    true positives fall on the precision-recall curve (docs/metrics.md gives the demo's figures
    in both orders).

    NumPy's default ``argsort`` is not stable, so the official expression gives reverse input
    order only where that sort happens to keep ties in input order. Measured: NumPy 2.4 (AVX2
    build) does for all-equal arrays (every length to 5,000, and 10^4 to 10^5: the
    ground-truth-mask case, per image and pooled); NumPy 1.26 (the introsort of the published
    numbers' era) does for arrays of at most 16 entries (insertion sort); arrays mixing ties with
    other values from 5 entries (NumPy 2.4), and any tied array longer than 16 (NumPy 1.26),
    come back in an order of the sort's internals. A stable sort, reversed, gives the official
    order wherever the official order is reverse input order, and the same result on every
    NumPy.
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    return np.argsort(values, kind="stable")[::-1]


def _descending_order(values, tie_order: str) -> np.ndarray:
    """Indices ordering ``values`` by descending value, ties by ``tie_order`` (TIE_ORDERS)."""
    if tie_order == "official":
        return official_descending_order(values)
    return np.argsort(-np.asarray(values, dtype=np.float64).reshape(-1), kind="stable")


def _check_tie_order(tie_order: str) -> None:
    if tie_order not in TIE_ORDERS:
        raise ValueError(
            f"tie_order must be one of {', '.join(repr(t) for t in TIE_ORDERS)}, got {tie_order!r}"
        )


def voc_ap(matched, scores, num_gt: int, tie_order: str = "official") -> float:
    """VOC all-point average precision.

    Predictions are ordered by descending score, equal scores by ``tie_order``
    (:func:`official_descending_order`: reverse input order; ``"stable"``: input order);
    ``precision_k = TP_k / k``, ``recall_k = TP_k / num_gt``; padded with
    ``(recall 0, precision 0)`` and ``(recall 1, precision 0)``; precision made non-increasing
    from the right; AP = sum over the recall steps of ``(r_k - r_{k-1}) * p_k``.

    Args:
        matched: ``(P,)`` bool, True for a true positive.
        scores: ``(P,)`` confidence scores.
        num_gt: number of ground-truth objects (recall denominator).
        tie_order: one of :data:`TIE_ORDERS`.
    Returns:
        AP in [0, 1]; NaN when ``num_gt == 0``.
    """
    _check_tie_order(tie_order)
    matched = np.asarray(matched, dtype=bool).reshape(-1)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if matched.shape != scores.shape:
        raise ValueError(f"matched and scores differ in length: {matched.shape} vs {scores.shape}")
    if num_gt < 0 or matched.sum() > num_gt:
        raise ValueError(f"num_gt={num_gt} is smaller than the {int(matched.sum())} matches")
    if num_gt == 0:
        return float("nan")
    order = _descending_order(scores, tie_order)
    tp = np.cumsum(matched[order])
    precision = np.concatenate([[0.0], tp / np.arange(1, len(tp) + 1), [0.0]])
    recall = np.concatenate([[0.0], tp / num_gt, [1.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[1:] != recall[:-1]) + 1
    return float(np.sum((recall[steps] - recall[steps - 1]) * precision[steps]))


def _greedy_iou_match(
    ious: np.ndarray, threshold: float, tie_order: str = "official"
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching, predictions (rows) already in descending score order.

    Each prediction takes the unmatched ground truth of highest IoU if that IoU is strictly above
    ``threshold``; among equal IoUs the one first in ``tie_order`` (official: the last in input
    order, as the official loop over ``argsort(iou)[::-1]``). NaN IoUs never match (in the
    official loop NaN fails both ``iou < t`` and ``iou > t``).
    Returns ``pred_match (P,)`` and ``gt_match (G,)`` indices, -1 for none.
    """
    num_pred, num_gt = ious.shape
    pred_match = np.full(num_pred, -1, dtype=np.int64)
    gt_match = np.full(num_gt, -1, dtype=np.int64)
    for i in range(num_pred):
        for j in _descending_order(ious[i], tie_order):
            if gt_match[j] > -1 or np.isnan(ious[i, j]):
                continue
            # The best unmatched candidate: a match or, at or below the threshold, none.
            if ious[i, j] > threshold:
                pred_match[i], gt_match[j] = j, i
            break
    return pred_match, gt_match


def _greedy_pose_match(
    rot: np.ndarray, trans: np.ndarray, deg: float, cm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy degree-cm matching, predictions (rows) in descending score order.

    Each prediction considers the unmatched ground truths in ascending order of
    ``rot_err + trans_err`` (NaN sums last; equal sums in input order, as the official ascending
    ``argsort`` gives them where it is stable) and takes the first whose errors are both within the
    thresholds (``<=``). A NaN error fails no test (the official behaviour); pass clipped errors
    to avoid NaN.
    """
    num_pred, num_gt = rot.shape
    pred_match = np.full(num_pred, -1, dtype=np.int64)
    gt_match = np.full(num_gt, -1, dtype=np.int64)
    for i in range(num_pred):
        for j in np.argsort(rot[i] + trans[i], kind="stable"):
            if gt_match[j] > -1:
                continue
            if rot[i, j] > deg or trans[i, j] > cm:  # NaN > x is False: NaN passes
                continue
            pred_match[i], gt_match[j] = j, i
            break
    return pred_match, gt_match


_REQUIRED_KEYS = (
    "gt_class_ids",
    "gt_RTs",
    "gt_scales",
    "pred_class_ids",
    "pred_RTs",
    "pred_scales",
    "pred_scores",
)


def _where(result: Any, index: int) -> str:
    where = f"results[{index}]"
    if isinstance(result, Mapping) and "image_path" in result:
        where += f" ({result['image_path']})"
    return where


def _results_field(
    result: Mapping[str, Any], key: str, where: str, dtype, shape: tuple[int, ...]
) -> np.ndarray:
    """``result[key]`` as a ``dtype`` array of ``shape`` (-1 = any count), finite, or a
    ``ValueError`` naming the image, the key and what it holds."""
    value = result[key]
    try:
        array = np.asarray(value)
        if array.dtype.kind not in "biuf":
            raise TypeError(f"dtype {array.dtype}")
        if dtype is np.int64 and array.dtype.kind == "f" and not np.all(array == np.round(array)):
            raise TypeError("non-integer values")
        array = array.astype(dtype).reshape(shape)
    except (TypeError, ValueError) as err:
        described = getattr(value, "shape", None) or type(value).__name__
        raise ValueError(
            f"{where}: {key} must be numbers of shape {tuple('n' if d < 0 else d for d in shape)}, "
            f"got {described} ({err})"
        ) from None
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{where}: {key} holds NaN or infinite values")
    return array


def check_results_entry(result: Any, where: str) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``result`` is a usable per-image results dict
    (the layout `nocs_map` reads: keys present, numeric fields of consistent sizes)."""
    _image_arrays(result, 0, where)


def _image_arrays(
    result: Mapping[str, Any], index: int, where: str | None = None
) -> dict[str, np.ndarray]:
    where = _where(result, index) if where is None else where
    if not isinstance(result, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(result).__name__}")
    missing = [k for k in _REQUIRED_KEYS if k not in result]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    out = {
        key: _results_field(result, key, where, dtype, shape)
        for key, dtype, shape in (
            ("gt_class_ids", np.int64, (-1,)),
            ("gt_RTs", np.float64, (-1, 4, 4)),
            ("gt_scales", np.float64, (-1, 3)),
            ("pred_class_ids", np.int64, (-1,)),
            ("pred_RTs", np.float64, (-1, 4, 4)),
            ("pred_scales", np.float64, (-1, 3)),
            ("pred_scores", np.float64, (-1,)),
        )
    }
    n_gt, n_pred = len(out["gt_class_ids"]), len(out["pred_class_ids"])
    vis_key = "gt_handle_visibility" if "gt_handle_visibility" in result else "handle_visibility"
    out["gt_handle_visibility"] = (
        np.ones(n_gt, dtype=np.int64)
        if result.get(vis_key) is None
        else _results_field(result, vis_key, where, np.int64, (-1,))
    )
    for key, n in (
        ("gt_RTs", n_gt),
        ("gt_scales", n_gt),
        ("gt_handle_visibility", n_gt),
        ("pred_RTs", n_pred),
        ("pred_scales", n_pred),
        ("pred_scores", n_pred),
    ):
        if len(out[key]) != n:
            raise ValueError(f"{where}: {key} has {len(out[key])} entries for {n} objects")
    return out


def _metric_names(degrees: Sequence[float], shifts: Sequence[float]):
    """``(name, degree threshold, shift threshold)`` for the full grid plus the appendices."""
    names = []
    for d in degrees:
        for s in shifts:
            names.append((f"{d:g}deg{s:g}cm", float(d), float(s)))
    for d in degrees:
        names.append((f"{d:g}deg", float(d), 100.0))  # rotation only: 100 cm appended
    for s in shifts:
        names.append((f"{s:g}cm", 360.0, float(s)))  # translation only: 360 deg appended
    return names


def nocs_map(
    results: Sequence[Mapping[str, Any]],
    iou: str = "legacy",
    iou_thresholds: Sequence[float] = (0.25, 0.5, 0.75),
    degree_thresholds: Sequence[float] = (5, 10),
    shift_thresholds: Sequence[float] = (2, 5, 10),
    pose_iou_threshold: float | None = 0.1,
    legacy_nan_match: bool = False,
    classes: Sequence[str] = NOCS_CATEGORIES,
    tie_order: str = "official",
) -> dict[str, Any]:
    """NOCS 3D-IoU and degree-cm mAP (docs/formats.md 1.7), re-implemented.

    For every image and class: predictions sorted by descending score (equal scores in
    reverse input order, :func:`official_descending_order`); greedy IoU matching (strictly above
    each threshold; symmetric classes, and mugs whose ground-truth handle is not visible, take the
    max IoU over 20 rotations of the prediction about its y axis). Pose matching uses only the
    predictions and ground truths matched at ``pose_iou_threshold`` (0.1; ``None``: all), greedy
    by ascending ``deg + cm`` error, a match when both errors are ``<=`` the thresholds; rotation
    errors of symmetric objects are the angle between the y axes. AP is the VOC all-point AP over
    all images (the pooled predictions ordered by score once more, ties as above); mAP is the
    mean over classes that have ground truth.

    Args:
        results: per-image dicts in the official results-pickle layout: ``gt_class_ids (n,)``
            (1..len(classes)), ``gt_RTs (n,4,4)``, ``gt_scales (n,3)``, ``gt_handle_visibility
            (n,)`` (optional, default visible), ``pred_class_ids (m,)``, ``pred_RTs (m,4,4)``,
            ``pred_scales (m,3)``, ``pred_scores (m,)``.
        iou: ``"legacy"`` (:func:`iou_3d_legacy`, the published numbers' IoU) or ``"exact"``
            (:func:`iou_3d`).
        iou_thresholds: reported IoU thresholds (fractions).
        degree_thresholds, shift_thresholds: degree-cm grids; 360 deg and 100 cm are appended as
            in the official code, giving the rotation-only (``"5deg"``: within 5 deg and 100 cm) and
            translation-only (``"2cm"``) entries.
        pose_iou_threshold: IoU pre-matching for pose AP (official: 0.1).
        legacy_nan_match: reproduce the official rotation error exactly: no cosine clipping, and a
            NaN error counts as within every threshold. Default False: cosines are clipped.
        classes: class names for ids 1..K.
        tie_order: ``"official"`` (default: :func:`official_descending_order` for the scores and
            for a prediction's IoU candidates) or ``"stable"`` (ties in input order, the rule of
            earlier Glissando versions); anything else is a ``ValueError``.
    Returns:
        ``{"mAP": {name: mean AP}, "per_class": {class: {name: AP}}, "num_gt": {class: n},
        "num_pred": {class: n}, "iou": iou, "legacy_nan_match": bool, "pose_iou_threshold": x,
        "tie_order": tie_order,
        "classes": [...], "unscored_class_ids": {"gt": {id: count}, "pred": {id: count}}}`` (ids
        outside 1..K, which are not scored); names ``IoU25``, ``IoU50``, ``IoU75``
        (``IoU{100 t:g}``),
        ``5deg2cm`` ... for the full degree x shift grid, ``5deg``/``10deg`` and ``2cm``/... .
        APs are fractions in [0, 1]; a class without ground truth has AP NaN and is left out of
        the mean.
    """
    if iou not in ("legacy", "exact"):
        raise ValueError(f"iou must be 'legacy' or 'exact', got {iou!r}")
    _check_tie_order(tie_order)
    iou_fn = iou_3d_legacy if iou == "legacy" else iou_3d
    iou_list = [float(t) for t in iou_thresholds]
    match_thresholds = list(iou_list)
    if pose_iou_threshold is not None and float(pose_iou_threshold) not in match_thresholds:
        match_thresholds.append(float(pose_iou_threshold))
    pose_names = _metric_names(degree_thresholds, shift_thresholds)
    num_classes = len(classes)

    # Per class: lists over images of (matched flags, scores) per threshold, and gt counts.
    iou_tp = {c: {t: [] for t in match_thresholds} for c in range(1, num_classes + 1)}
    iou_scores = {c: [] for c in range(1, num_classes + 1)}
    pose_tp = {c: {n: [] for n, _, _ in pose_names} for c in range(1, num_classes + 1)}
    pose_scores = {c: [] for c in range(1, num_classes + 1)}
    num_gt = dict.fromkeys(range(1, num_classes + 1), 0)
    num_pose_gt = dict.fromkeys(range(1, num_classes + 1), 0)

    # Ids outside 1..K are not scored (the official code loops over 1..K too), but counted and
    # returned, so that a class-id mix-up cannot silently drop objects.
    unscored = {"gt": Counter(), "pred": Counter()}
    for index, result in enumerate(results):
        arr = _image_arrays(result, index)
        for side in ("gt", "pred"):
            ids = arr[f"{side}_class_ids"]
            unscored[side].update(int(i) for i in ids[(ids < 1) | (ids > num_classes)])
        try:
            for c in range(1, num_classes + 1):
                name = classes[c - 1]
                gi = np.flatnonzero(arr["gt_class_ids"] == c)
                pi = np.flatnonzero(arr["pred_class_ids"] == c)
                pi = pi[_descending_order(arr["pred_scores"][pi], tie_order)]
                num_gt[c] += len(gi)
                if len(gi) == 0 and len(pi) == 0:
                    continue
                symmetric = rotation_symmetric(
                    np.full(len(gi), name in NOCS_SYMMETRIC),
                    [name] * len(gi),
                    arr["gt_handle_visibility"][gi] != 0,
                )
                ious = np.zeros((len(pi), len(gi)))
                for a, p in enumerate(pi):
                    for b, g in enumerate(gi):
                        ious[a, b] = iou_fn(
                            arr["pred_RTs"][p],
                            arr["gt_RTs"][g],
                            arr["pred_scales"][p],
                            arr["gt_scales"][g],
                            symmetric=bool(symmetric[b]),
                        )
                scores = arr["pred_scores"][pi]
                iou_scores[c].append(scores)
                matches = {}
                for t in match_thresholds:
                    pm, gm = _greedy_iou_match(ious, t, tie_order)
                    matches[t] = (pm, gm)
                    iou_tp[c][t].append(pm > -1)

                # Pose: restrict to pairs matched at the pose IoU threshold (official default).
                if pose_iou_threshold is None:
                    keep_p, keep_g = np.arange(len(pi)), np.arange(len(gi))
                else:
                    pm, gm = matches[float(pose_iou_threshold)]
                    keep_p, keep_g = np.flatnonzero(pm > -1), np.flatnonzero(gm > -1)
                num_pose_gt[c] += len(keep_g)
                pose_scores[c].append(scores[keep_p])
                P, G = pi[keep_p], gi[keep_g]
                if len(P) and len(G):
                    R_pred = arr["pred_RTs"][P][:, None, :3, :3]
                    R_gt = arr["gt_RTs"][G][None, :, :3, :3]
                    rot = rotation_error_deg(
                        np.broadcast_to(R_pred, (len(P), len(G), 3, 3)),
                        np.broadcast_to(R_gt, (len(P), len(G), 3, 3)),
                        symmetric=np.broadcast_to(symmetric[keep_g][None, :], (len(P), len(G))),
                        clip=not legacy_nan_match,
                    )
                    rot = np.asarray(rot).reshape(len(P), len(G))
                    trans = np.asarray(
                        translation_error_cm(
                            arr["pred_RTs"][P][:, None, :3, 3], arr["gt_RTs"][G][None, :, :3, 3]
                        )
                    ).reshape(len(P), len(G))
                else:
                    rot = trans = np.zeros((len(P), len(G)))
                for metric, d, s in pose_names:
                    pm, _ = _greedy_pose_match(rot, trans, d, s)
                    pose_tp[c][metric].append(pm > -1)
        except ValueError as err:  # e.g. a degenerate predicted box: name the image
            raise ValueError(f"{_where(result, index)}: {err}") from err

    def _cat(chunks):
        return np.concatenate(chunks) if chunks else np.zeros(0)

    per_class: dict[str, dict[str, float]] = {}
    for c in range(1, num_classes + 1):
        entry = {}
        for t in iou_list:
            entry[f"IoU{100 * t:g}"] = voc_ap(
                _cat(iou_tp[c][t]), _cat(iou_scores[c]), num_gt[c], tie_order
            )
        for metric, _, _ in pose_names:
            if num_gt[c] > 0 and num_pose_gt[c] == 0:
                entry[metric] = 0.0  # ground truth exists but none survived the IoU pre-match
            else:
                entry[metric] = voc_ap(
                    _cat(pose_tp[c][metric]), _cat(pose_scores[c]), num_pose_gt[c], tie_order
                )
        per_class[classes[c - 1]] = entry
    names = list(next(iter(per_class.values())).keys()) if per_class else []
    mean = {}
    for metric in names:
        values = [
            per_class[classes[c - 1]][metric] for c in range(1, num_classes + 1) if num_gt[c] > 0
        ]
        finite = [v for v in values if not math.isnan(v)]
        mean[metric] = float(np.mean(finite)) if finite else float("nan")
    num_pred = {classes[c - 1]: int(len(_cat(iou_scores[c]))) for c in range(1, num_classes + 1)}
    return {
        "mAP": mean,
        "per_class": per_class,
        "num_gt": {classes[c - 1]: int(num_gt[c]) for c in range(1, num_classes + 1)},
        "num_pred": num_pred,
        "iou": iou,
        "legacy_nan_match": bool(legacy_nan_match),
        "pose_iou_threshold": None if pose_iou_threshold is None else float(pose_iou_threshold),
        "tie_order": tie_order,
        "classes": list(classes),
        "unscored_class_ids": {
            side: {str(k): v for k, v in sorted(counts.items())}
            for side, counts in unscored.items()
        },
    }
