"""Per-object records and their metrics: what every protocol and table of the evaluation reads.

A record is one object crop's dict (numpy arrays and Python scalars) as
:func:`glissando.evaluation.inference.predict_dataset` makes it: the network's ``pred_points (N,
3)``, ``R_pred``, ``t_pred``, ``s_pred`` (and ``category_pred_id``) beside the ground truth.
Per object crop :func:`object_metrics` adds (units of docs/conventions.md):

- ``chamfer_x1000``: squared-distance Chamfer, two directions summed, between the predicted and the
  ground-truth canonical clouds (NOCS frame, diagonal 1), x1000;
- ``app_0.2`` / ``app_0.5``: APP (docs/formats.md 1.8) between the ground-truth cloud under the
  ground-truth pose and the predicted cloud under the predicted pose (metres);
- ``rot_err_deg`` (symmetric categories and hidden-handle mugs: angle between the y axes),
  ``trans_err_cm`` and ``acc_10deg10cm`` (both within 10 degrees and 10 cm);
- ``scale_err_pct``: ``100 |s_hat / s - 1|``;
- ``rot_under_10deg`` / ``20deg`` / ``30deg``: 1 where the rotation error is below the angle
  (their means are the shares), and per category ``rot_err_median_deg``, the median rotation
  error (:data:`CATEGORY_STATISTICS`; "overall" is again the mean over categories);
- scale-agnostic pose (LaPose's: one RGB image fixes the metric scale only up to a factor that
  multiplies the size and the depth alike): ``trans_err_diag``, ``|| t_hat / s_hat - t / s ||``,
  the translation error in units of each box's own diagonal, and ``acc_10deg_0.2d``: within 10
  degrees and 0.2 diagonals. A prediction whose size and depth share one error factor (the
  scale-depth ambiguity) is exact by these metrics.

Scale-dependent metrics (APP, 3D IoU mAP) are computed with the predicted scale and again with the
ground-truth scale (rows labelled "GT scale"). Per-category values are means over the objects of
the category; **overall = mean over categories** (the paper's convention, stated in its rebuttal
note); ``all_objects`` in metrics.json is the mean over every object.

"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from glissando.categories import rotation_symmetric

#: Per-object metrics aggregated in the tables (name -> higher is better).
OBJECT_METRICS = {
    "chamfer_x1000": False,
    "app_0.2": True,
    "app_0.5": True,
    "app_0.2_gt_scale": True,
    "app_0.5_gt_scale": True,
    "rot_err_deg": False,
    "trans_err_cm": False,
    "acc_10deg10cm": True,
    "scale_err_pct": False,
    "rot_under_10deg": True,
    "rot_under_20deg": True,
    "rot_under_30deg": True,
    "trans_err_diag": False,
    "acc_10deg_0.2d": True,
    "category_acc": True,  # only for models with the auxiliary category head
    "pix3d_chamfer_x1000": False,  # Pix3D only: the Table 4 protocol (glissando.evaluation.pix3d)
}

#: Per-category statistics other than the mean: name -> (per-object metric, statistic).
CATEGORY_STATISTICS = {"rot_err_median_deg": ("rot_err_deg", np.median)}


def _posed(points: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    return s * points @ np.asarray(R).T + np.asarray(t)


def object_metrics(records: list[dict[str, Any]]) -> None:
    """Add the per-object metrics of the module docstring to every record (in place)."""
    from glissando import metrics

    if not records:
        return
    has_points = all("points" in r for r in records)
    if has_points:
        pred = np.stack([r["pred_points"] for r in records])
        gt = np.stack([r["points"] for r in records])
        chamfer = np.asarray(metrics.chamfer_x1000(pred, gt), dtype=float).reshape(-1)
    for i, record in enumerate(records):
        symmetric = bool(
            rotation_symmetric(record["symmetric"], record["category"], record["handle_visible"])
        )
        rot = float(metrics.rotation_error_deg(record["R_pred"], record["R"], symmetric=symmetric))
        trans = float(metrics.translation_error_cm(record["t_pred"], record["t"]))
        record["rot_err_deg"] = rot
        record["trans_err_cm"] = trans
        record["acc_10deg10cm"] = float(rot < 10.0 and trans < 10.0)
        record["scale_err_pct"] = 100.0 * abs(record["s_pred"] / record["s"] - 1.0)
        for angle in (10, 20, 30):
            record[f"rot_under_{angle}deg"] = float(rot < angle)
        relative = np.asarray(record["t_pred"], np.float64) / float(record["s_pred"])
        relative = relative - np.asarray(record["t"], np.float64) / float(record["s"])
        record["trans_err_diag"] = float(np.linalg.norm(relative))
        record["acc_10deg_0.2d"] = float(rot < 10.0 and record["trans_err_diag"] < 0.2)
        if "category_pred_id" in record:
            record["category_acc"] = float(int(record["category_pred_id"]) == record["category_id"])
        if has_points:
            record["chamfer_x1000"] = float(chamfer[i])
            gt_posed = _posed(record["points"], record["R"], record["t"], record["s"])
            for label, scale in (("", record["s_pred"]), ("_gt_scale", record["s"])):
                pred_posed = _posed(
                    record["pred_points"], record["R_pred"], record["t_pred"], float(scale)
                )
                for alpha in (0.2, 0.5):
                    record[f"app_{alpha}{label}"] = float(
                        metrics.app(gt_posed, pred_posed, alpha=alpha)
                    )


def aggregate(records: Sequence[Mapping[str, Any]], categories: Sequence[str]) -> dict:
    """``{category: {metric: mean, "count": n}, "overall": category mean, "all_objects": ...}``."""
    out: dict[str, dict[str, float]] = {}
    for category in categories:
        rows = [r for r in records if r["category"] == category]
        if rows:
            out[category] = _summary(rows)
    present = [c for c in categories if c in out]
    overall: dict[str, float] = {"count": int(sum(out[c]["count"] for c in present))}
    for name in (*OBJECT_METRICS, *CATEGORY_STATISTICS):
        values = [out[c][name] for c in present if name in out[c]]
        if values:
            overall[name] = float(np.mean(values))
    out["overall"] = overall
    out["all_objects"] = _summary(records)
    return out


def _summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """The count, the mean of every metric of :data:`OBJECT_METRICS` over ``rows`` (finite
    values) and the :data:`CATEGORY_STATISTICS`."""
    entry: dict[str, float] = {"count": len(rows)}
    for name in OBJECT_METRICS:
        values = [r[name] for r in rows if name in r and np.isfinite(r[name])]
        if values:
            entry[name] = float(np.mean(values))
    entry.update(_category_statistics(rows))
    return entry


def _category_statistics(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    out = {}
    for name, (metric, statistic) in CATEGORY_STATISTICS.items():
        values = [r[metric] for r in rows if metric in r and np.isfinite(r[metric])]
        if values:
            out[name] = float(statistic(values))
    return out


def size_depth_bound(records: Sequence[Mapping[str, Any]], categories: Sequence[str]) -> dict:
    """What a masked crop of a generated object can reveal (:mod:`glissando.synth.bounds`), in
    the shape of :func:`aggregate`: per category the lowest expected ``scale_err_pct`` of any
    predictor that cannot see the size, the mean ``trans_err_cm`` it leaves on these objects
    (true ``t``, ``s``) and, as ``acc_10deg10cm``, the share of them it places within 10 cm
    (with an exact rotation: the highest 10deg10cm such a predictor reaches), with
    ``overall`` the mean over categories. Only for datasets the generator wrote
    (`glissando.synth.generate.is_generated_dataset`)."""
    from glissando.synth.bounds import scale_error_bound, translation_error_bound_cm

    rows = []
    for record in records:
        category = record["category"]
        translation_cm = float(translation_error_bound_cm(record["t"], [record["s"]], category)[0])
        rows.append(
            {
                "category": category,
                "scale_err_pct": 100.0 * scale_error_bound(category),
                "trans_err_cm": translation_cm,
                "acc_10deg10cm": float(translation_cm < 10.0),
            }
        )
    bound = aggregate(rows, categories)
    bound.pop("all_objects", None)
    return bound


def records_by_image(records: Sequence[Mapping[str, Any]]) -> dict[str, list]:
    """Records grouped by ``image_id``, in order of first appearance."""
    by_image: dict[str, list[Mapping[str, Any]]] = {}
    for record in records:
        by_image.setdefault(record["image_id"], []).append(record)
    return by_image


def json_ready(value: Any) -> Any:
    """numpy scalars / arrays inside dicts and lists -> JSON-ready Python values."""
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
