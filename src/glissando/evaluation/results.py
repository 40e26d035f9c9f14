"""The official NOCS results-pickle layout (docs/formats.md 1.5) built from the records, and the
NOCS mAP computed on it.

The NOCS mAP family (3D IoU 25/50/75, 5deg2cm ... 10deg10cm) is computed by
:func:`glissando.evaluation.nocs_map.nocs_map` from per-image predictions (one prediction per
ground-truth object crop, score 1), which are also written as official-style results pickles
(``results/results_<split>_<image>.pkl``) for other tools.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando import geometry
from glissando.evaluation.nocs_map import nocs_map
from glissando.evaluation.records import json_ready, records_by_image


def cloud_extents(points: np.ndarray) -> np.ndarray:
    """Tight-bbox extents ``(3,)`` of a canonical cloud (NOCS-normalised units): the
    ``gt_scales`` / ``pred_scales`` of the results pickles."""
    return points.max(axis=0) - points.min(axis=0)


def srt_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 sRT of a record's (float32) pose in float64 (:func:`geometry.compose_srt`)."""
    return geometry.compose_srt(
        float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    )


def yxyx_box(box: np.ndarray) -> list[float]:
    """A pixel-edge ``(x0, y0, x1, y1)`` box in the results pickles' ``[y1, x1, y2, x2]`` order."""
    return [float(box[1]), float(box[0]), float(box[3]), float(box[2])]


def ground_truth_arrays(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ground-truth keys of an official results pickle for the records of one image:
    ``gt_class_ids (n,)``, ``gt_RTs (n,4,4)``, ``gt_scales (n,3)`` (extents of the ground-truth
    cloud), ``gt_handle_visibility (n,)``, ``gt_bboxes (n,4)`` [y1,x1,y2,x2] (the crop boxes)."""
    return {
        "gt_class_ids": np.array([r["category_id"] for r in rows], dtype=np.int64),
        "gt_RTs": np.stack([srt_matrix(r["s"], r["R"], r["t"]) for r in rows]),
        # Without ground-truth shapes (Objectron), the predicted cloud's extents stand in.
        "gt_scales": np.stack(
            [cloud_extents(r["points"] if "points" in r else r["pred_points"]) for r in rows]
        ),
        "gt_handle_visibility": np.array([int(r["handle_visible"]) for r in rows]),
        "gt_bboxes": np.array([yxyx_box(r["crop_box"]) for r in rows], dtype=np.float64),
    }


def image_results(records: Sequence[Mapping[str, Any]], gt_scale: bool = False) -> list[dict]:
    """Per-image dicts in the layout of the official NOCS results pickles (docs/formats.md 1.5).

    Keys: ``image_id``, ``image_path``, the ground truth of :func:`ground_truth_arrays`,
    ``pred_class_ids``, ``pred_RTs``, ``pred_scales`` (extents of the predicted cloud),
    ``pred_scores`` (1: one prediction per ground-truth object, i.e. ground-truth detection),
    ``pred_bboxes``. ``gt_scale=True`` puts the ground-truth ``s`` in the predicted sRT.
    """
    results = []
    for image_id, rows in records_by_image(records).items():
        truth = ground_truth_arrays(rows)
        results.append(
            {
                "image_id": image_id,
                "image_path": image_id,
                **truth,
                "pred_class_ids": truth["gt_class_ids"].copy(),
                "pred_RTs": np.stack(
                    [
                        srt_matrix(r["s"] if gt_scale else r["s_pred"], r["R_pred"], r["t_pred"])
                        for r in rows
                    ]
                ),
                "pred_scales": np.stack([cloud_extents(r["pred_points"]) for r in rows]),
                "pred_scores": np.ones(len(rows)),
                "pred_bboxes": truth["gt_bboxes"].copy(),
            }
        )
    return results


def write_results_pickles(results: Sequence[Mapping], folder: Path, split: str) -> int:
    """One ``results_<split>_<image>.pkl`` per image (numpy arrays and builtins only)."""
    folder.mkdir(parents=True, exist_ok=True)
    for result in results:
        name = str(result["image_id"]).replace("/", "_").replace("\\", "_")
        with open(folder / f"results_{split}_{name}.pkl", "wb") as handle:
            pickle.dump({k: v for k, v in result.items() if k != "image_id"}, handle, protocol=4)
    return len(results)


def nocs_map_metrics(results: Sequence[Mapping]) -> dict | None:
    """The NOCS mAP family (:func:`glissando.evaluation.nocs_map.nocs_map`) with the legacy IoU
    of the official code (the published numbers') and with the exact oriented-box IoU:
    ``{"legacy": ..., "exact": ...}``; None when there are no results."""
    if not results:
        return None
    return {
        "legacy": json_ready(nocs_map(list(results), iou="legacy")),
        "exact": json_ready(nocs_map(list(results), iou="exact")),
    }
