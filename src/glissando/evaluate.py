"""Evaluation of a checkpoint over a split: ``metrics.json``, ``report.md``, figures, pickles.

Inference follows the paper: the point encoder is never run (z = 0, no point cloud, no pose in).
Per object crop we compute (units of docs/conventions.md):

- ``chamfer_x1000``: squared-distance Chamfer, two directions summed, between the predicted and the
  ground-truth canonical clouds (NOCS frame, diagonal 1), x1000;
- ``app_0.2`` / ``app_0.5``: APP (docs/formats.md 1.8) between the ground-truth cloud under the
  ground-truth pose and the predicted cloud under the predicted pose (metres);
- ``rot_err_deg`` (symmetric categories and hidden-handle mugs: angle between the y axes),
  ``trans_err_cm`` and ``acc_10deg10cm`` (both within 10 degrees and 10 cm);
- ``scale_err_pct``: ``100 |s_hat / s - 1|``.

Scale-dependent metrics (APP, 3D IoU mAP) are computed with the predicted scale and again with the
ground-truth scale (rows labelled "GT scale"). Per-category values are means over the objects of
the category; **overall = mean over categories** (the paper's convention, stated in its rebuttal
note); ``all_objects`` in metrics.json is the mean over every object.

The NOCS mAP family (3D IoU 25/50/75, 5deg2cm ... 10deg10cm) is computed by
:func:`glissando.metrics.nocs_map` from per-image predictions (one prediction per ground-truth
object crop, score 1), which are also written as official-style results pickles
(``results/results_<split>_<image>.pkl``) for other tools.
With ``detections`` (NOCS splits) it is computed again on predictions of every detection of a
Mask R-CNN detection set (:mod:`glissando.detections`: the peers' protocol, false positives
included), with its own pickles in ``results_detections/``.

Baselines in the same report: **category mean** (per category, the *medoid* training shape, i.e. the
training instance with the lowest mean Chamfer to the other training instances, with the chordal
mean rotation, the mean log scale and the mean translation in the crop parameterisation of the
training split: centre offset from the crop centre in crop sides and metric crop width at the
object, ``z W / f``) and, when given, a second checkpoint (``--baseline``, e.g. Glissando-Net*).

Pix3D (paper Table 4): also ``pix3d_chamfer_x1000``, the Total3D-comparable Chamfer protocol of
:mod:`glissando.pix3d_eval`, tabled per category in the paper's order with the paper's rows
beside ours (S1 or S2 by the split).

Occlusion study (paper Table 7, docs/evaluation.md): ``occlusion_images`` random images of the
split (default 2,000, seeded; every object of a drawn image is evaluated; the list is written to
``occlusion_images.json``), evaluated without occlusion and with a black block of 1/3 at the
bottom, centre, left, right or top (the loader's ``occlusion`` option; ``occlusion_on`` "crop":
1/3 of the object's crop, "image": 1/3 of the full frame), Chamfer and 10deg10cm per case.
"""

from __future__ import annotations

import json
import math
import pickle
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando import geometry
from glissando.categories import rotation_symmetric
from glissando.data.augment import OCCLUSIONS
from glissando.errors import UserError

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
    "category_acc": True,  # only for models with the auxiliary category head
    "pix3d_chamfer_x1000": False,  # Pix3D only: the Table 4 protocol (glissando.pix3d_eval)
}
#: What `predict_dataset` takes from the network (the rest of a record is ground truth).
PREDICTION_KEYS = ("pred_points", "R_pred", "t_pred", "s_pred", "category_pred_id")
_MODEL_KEYS = frozenset(("image", *PREDICTION_KEYS, *OBJECT_METRICS))


# --------------------------------------------------------------------------------------------------
# Inference


def _batches(dataset, batch_size: int, num_workers: int):
    import torch

    from glissando.data.schema import SkipBadSamples, skip_bad_collate

    loader = torch.utils.data.DataLoader(
        SkipBadSamples(dataset),
        batch_size=batch_size,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=skip_bad_collate,
    )
    yield from loader


def _network_predictions(model, batch: Mapping, device: str) -> dict[str, np.ndarray]:
    """``pred_points (B, N, 3)``, ``R_pred (B, 3, 3)``, ``t_pred (B, 3)``, ``s_pred (B,)`` (and
    ``category_pred_id (B,)`` for a model with the auxiliary category head) of one collated
    batch, from a ``GlissandoNet`` (torch, no_grad) or a :class:`glissando.predict.Predictor`
    (its :meth:`~glissando.predict.Predictor.run_crops`, whatever its backend: onnxruntime, int8
    included)."""
    from glissando.predict import Predictor
    from glissando.train.module import category_input_of

    category_id = category_input_of(model, batch)
    if isinstance(model, Predictor):
        out = model.run_crops(
            batch["image"].float().numpy(),
            batch["K_crop"].float().numpy(),
            None if category_id is None else category_id.numpy(),
        )
        return {
            "pred_points": out["points"],
            "R_pred": out["rotation"],
            "t_pred": out["translation"],
            "s_pred": out["scale"].reshape(-1),
        }
    output = model(
        batch["image"].to(device),
        batch["K_crop"].to(device),
        category_id=None if category_id is None else category_id.to(device),
    )
    pred = {
        "pred_points": output.points.float().cpu().numpy(),
        "R_pred": output.rotation.float().cpu().numpy(),
        "t_pred": output.translation.float().cpu().numpy(),
        "s_pred": output.scale.float().reshape(-1).cpu().numpy(),
    }
    if output.category_logits is not None:
        from glissando.model import predicted_category_ids

        # The auxiliary category head's guess, scored as category_acc.
        pred["category_pred_id"] = predicted_category_ids(output.category_logits).cpu().numpy()
    return pred


def predict_dataset(
    model,
    dataset,
    batch_size: int = 32,
    num_workers: int = 0,
    device: str = "cpu",
    keep_images: int = 0,
    progress: bool = False,
) -> tuple[list[dict[str, Any]], int]:
    """Run ``model`` (eval mode, z = 0) over ``dataset``.

    ``model`` is a ``GlissandoNet`` (run with torch on ``device``) or a
    :class:`glissando.predict.Predictor` (its own backend and device: an exported ONNX model,
    int8 included, is evaluated by exactly the code that evaluates the network).

    Returns ``(records, skipped)``: one dict of numpy arrays per object (``pred_points (N,3)``,
    ``R_pred``, ``t_pred``, ``s_pred``, ground truth ``points``, ``R``, ``t``, ``s``, ``K_crop``,
    ``category``, ``symmetric``, ``handle_visible``, ``image_id``, ``instance_id``, ``crop_box``;
    the first ``keep_images`` records also keep ``image (3,H,W)``) and the number of bad samples
    skipped.
    """
    import torch

    from glissando.predict import Predictor

    if not isinstance(model, Predictor):
        model = model.to(device).eval()
    records: list[dict[str, Any]] = []
    skipped = 0
    total = len(dataset)
    start = time.perf_counter()
    with torch.no_grad():
        for batch in _batches(dataset, batch_size, num_workers):
            if batch is None:
                skipped += batch_size
                continue
            skipped += len(batch.get("skipped") or [])
            pred = _network_predictions(model, batch, device)
            B = pred["R_pred"].shape[0]
            for i in range(B):
                record = {k: v[i] for k, v in pred.items()}
                for key in ("R", "t", "K_crop", "crop_box"):
                    record[key] = batch[key][i].float().numpy()
                record["s"] = float(batch["s"].reshape(-1)[i])
                if batch.get("points") is not None:
                    record["points"] = batch["points"][i].float().numpy()
                for key in ("category", "image_id", "instance_id"):
                    record[key] = batch[key][i]
                record["category_id"] = int(batch["category_id"][i])
                record["symmetric"] = bool(batch["symmetric"][i])
                record["handle_visible"] = bool(batch["handle_visible"][i])
                if len(records) < keep_images:
                    record["image"] = batch["image"][i].float().numpy()
                records.append(record)
            if progress:
                done = len(records) + skipped
                rate = done / max(time.perf_counter() - start, 1e-9)
                print(f"    {done}/{total} objects ({rate:.1f}/s)", flush=True)
    return records, skipped


# --------------------------------------------------------------------------------------------------
# Per-object metrics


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
        if not rows:
            continue
        entry: dict[str, float] = {"count": len(rows)}
        for name in OBJECT_METRICS:
            values = [r[name] for r in rows if name in r and np.isfinite(r[name])]
            if values:
                entry[name] = float(np.mean(values))
        out[category] = entry
    present = [c for c in categories if c in out]
    overall: dict[str, float] = {"count": int(sum(out[c]["count"] for c in present))}
    for name in OBJECT_METRICS:
        values = [out[c][name] for c in present if name in out[c]]
        if values:
            overall[name] = float(np.mean(values))
    out["overall"] = overall
    everything: dict[str, float] = {"count": len(records)}
    for name in OBJECT_METRICS:
        values = [r[name] for r in records if name in r and np.isfinite(r[name])]
        if values:
            everything[name] = float(np.mean(values))
    out["all_objects"] = everything
    return out


# --------------------------------------------------------------------------------------------------
# NOCS mAP and results pickles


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


def records_by_image(records: Sequence[Mapping[str, Any]]) -> dict[str, list]:
    """Records grouped by ``image_id``, in order of first appearance."""
    by_image: dict[str, list[Mapping[str, Any]]] = {}
    for record in records:
        by_image.setdefault(record["image_id"], []).append(record)
    return by_image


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
    """The NOCS mAP family (:func:`glissando.metrics.nocs_map`) with the legacy IoU of the
    official code (the published numbers') and with the exact oriented-box IoU:
    ``{"legacy": ..., "exact": ...}``; None when there are no results."""
    from glissando import metrics

    if not results:
        return None
    return {
        "legacy": _plain(metrics.nocs_map(list(results), iou="legacy")),
        "exact": _plain(metrics.nocs_map(list(results), iou="exact")),
    }


def _plain(value: Any) -> Any:
    """numpy scalars / arrays inside dicts and lists -> JSON-ready Python values."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# --------------------------------------------------------------------------------------------------
# Category-mean baseline (glissando.baseline)


def category_mean_records(train_set, records: Sequence[Mapping[str, Any]]) -> list[dict]:
    """The category-mean baseline, fitted on up to 600 objects of ``train_set``, in place of
    the model in ``records`` (from `predict_dataset`, the first with its ``image``), scored by
    `object_metrics`."""
    from glissando.baseline import CategoryMeanBaseline

    mean = CategoryMeanBaseline().fit(train_set, max_samples=600)
    H, W = records[0]["image"].shape[-2:] if "image" in records[0] else (0, 0)
    mean_records = baseline_records(mean, records, (int(W), int(H)))
    object_metrics(mean_records)
    return mean_records


def baseline_records(baseline, records: Sequence[Mapping[str, Any]], image_size_wh) -> list[dict]:
    """Ground truth of ``records`` with the predictions of ``baseline`` (a fitted
    :class:`glissando.baseline.CategoryMeanBaseline`) in place of the model's."""
    out = []
    for record in records:
        # Ground truth only: nothing the model predicted, nor a metric computed from it.
        row = {k: v for k, v in record.items() if k not in _MODEL_KEYS}
        row.update(baseline.predict({**record, "image_size": image_size_wh}))
        out.append(row)
    return out


# --------------------------------------------------------------------------------------------------
# Entry point


def _figure_items(records: Sequence[Mapping[str, Any]], count: int) -> list[Mapping[str, Any]]:
    """Up to ``count`` records with images, one per category first, then in order."""
    with_image = [i for i, r in enumerate(records) if "image" in r]
    chosen, seen = [], set()
    for i in with_image:
        if records[i]["category"] not in seen:
            chosen.append(i)
            seen.add(records[i]["category"])
    for i in with_image:
        if len(chosen) >= count:
            break
        if i not in chosen:
            chosen.append(i)
    return [records[i] for i in chosen[:count]]


def evaluation_data_config(hparams: Mapping, data_root: str | Path) -> dict:
    """A checkpoint's training ``data`` config as evaluation uses it: ``data_root`` as root, no
    augmentation, no occlusion, no point hierarchy."""
    return dict(
        hparams["train"]["data"],
        root=str(data_root),
        occlusion=None,
        occlusion_on="crop",
        augment=False,
        hierarchy_in_workers=False,
    )


#: ``evaluate(train_split=...)``: fit the category-mean baseline on the checkpoint's own
#: training splits (``data.train_splits`` of its config).
TRAINING_SPLITS = "training"


def _detection_source(detections, dataset_name: str, data_root, split: str):
    """The :class:`glissando.detections.DetectionFolder` of ``evaluate(detections=...)`` (None
    when not asked for), resolved before anything is written."""
    if detections is None or detections is False:
        return None
    from glissando import detections as detection_files

    if dataset_name != "nocs":
        raise UserError(
            f"--detections: detection-based evaluation is the NOCS (REAL275 / CAMERA) protocol; "
            f"this checkpoint's dataset is {dataset_name}"
        )
    folder = detection_files.default_folder(data_root, split) if detections is True else detections
    return detection_files.open_folder(folder)


def _evaluate_detections(
    model, hparams, dataset, records, source, out_dir, split, batch_size, device
) -> dict:
    """The detection protocol (:mod:`glissando.detections`): per-image results pickles in
    ``out_dir/results_detections`` and the ``detections`` section of metrics.json."""
    from glissando.data.registry import base_datasets
    from glissando.detections import detection_results
    from glissando.predict import Predictor

    images = {}
    for part in base_datasets(dataset):
        for record in part.records:
            images[record["image"]] = (
                Path(part.root) / f"{record['image']}_color.png",
                np.asarray(record["K"], dtype=np.float64),
            )
    predictor = Predictor(model, hparams, device=device, batch_size=batch_size)
    results, counts = detection_results(predictor, records, images, source)
    folder = "results_detections"
    write_results_pickles(results, out_dir / folder, split)
    return {
        "protocol": "Mask R-CNN detections (the peers' protocol): crops from the detected "
        "masks, the detector's classes and scores, false positives included",
        "source": str(source.folder),
        "format": source.format,
        "results": folder,
        **counts,
        "nocs_map": {"Glissando-Net": nocs_map_metrics(results)},
    }


def _dropped(dataset) -> dict[str, int]:
    """What the loaders under ``dataset`` left out, per reason (known bad samples, filters)."""
    from collections import Counter

    from glissando.data.registry import base_datasets

    total: Counter = Counter()
    for part in base_datasets(dataset):
        total.update(dict(getattr(part, "dropped", {}) or {}))
    return dict(total)


#: The occlusion protocol's defaults: the paper's 2K images, drawn with this seed.
OCCLUSION_IMAGES = 2000
OCCLUSION_SEED = 0


def occlusion_samples(dataset, split: str, n_images: int, seed: int):
    """The occlusion protocol's sample: every object of ``n_images`` random images of ``dataset``
    (`glissando.data.samples.image_list`), as ``(Subset, sample list)``. A dataset that cannot
    name its samples' images has one object per image (Pix3D, Objectron frames): ``n_images``
    random samples then, and the list is None."""
    import torch

    from glissando.data import samples
    from glissando.data.registry import subset

    if not callable(getattr(dataset, "sample_names", None)):
        chosen = subset(dataset, n_images, seed)
        if not isinstance(chosen, torch.utils.data.Subset):
            chosen = torch.utils.data.Subset(dataset, list(range(len(dataset))))
        return chosen, None
    listed = samples.image_list(dataset, split, n_images, seed)
    return samples.select_samples(dataset, listed, where="occlusion images"), listed


def _occlusion_study(model, load, present, batch_size, num_workers, device, say):
    """Paper Table 7: ``{case: overall metrics}`` for no occlusion on the study's images
    (``"none"``), each block position of :data:`glissando.data.augment.OCCLUSIONS` and their
    average (``"average over occlusions"``; the paper's "overall", equal-size cases)."""
    rows: dict[str, Mapping] = {}
    for where in (None, *OCCLUSIONS):
        say(f"evaluate: occlusion {where or 'none'}")
        occluded, _ = predict_dataset(model, load(where), batch_size, num_workers, device)
        object_metrics(occluded)
        rows[where or "none"] = aggregate(occluded, present)["overall"]
    occluded_values = [rows[w] for w in OCCLUSIONS]
    rows["average over occlusions"] = {
        k: float(np.mean([v[k] for v in occluded_values if k in v]))
        for k in ("chamfer_x1000", "acc_10deg10cm")
        if any(k in v for v in occluded_values)
    }
    return rows


def _write_figures(records, out_dir: Path, checkpoint, metrics_csv) -> dict[str, str]:
    """``figures/{qualitative,overlays,curves}.png`` (what the records allow); returns the
    paths written, relative to ``out_dir``."""
    from glissando import report

    figure_paths: dict[str, str] = {}
    items = _figure_items(records, 6)
    if items and all("points" in r for r in items):
        report.qualitative_grid(
            [
                {
                    "image": r["image"],
                    "gt_points": r["points"],
                    "R_gt": r["R"],
                    "pred_points": r["pred_points"],
                    "R_pred": r["R_pred"],
                    "label": f"{r['category']} ({r['chamfer_x1000']:.2f}, "
                    f"{r['rot_err_deg']:.0f} deg)",
                }
                for r in items
            ],
            out_dir / "figures" / "qualitative.png",
        )
        figure_paths["qualitative"] = "figures/qualitative.png"
    overlay_items = _figure_items(records, 8)
    if overlay_items:
        report.overlay_grid(
            [
                {
                    "image": r["image"],
                    "K_crop": r["K_crop"],
                    "R": r["R_pred"],
                    "t": r["t_pred"],
                    "s": r["s_pred"],
                    "points": r["pred_points"],
                    "label": f"{r['category']}: {r['rot_err_deg']:.0f} deg, "
                    f"{r['trans_err_cm']:.1f} cm",
                }
                for r in overlay_items
            ],
            out_dir / "figures" / "overlays.png",
        )
        figure_paths["overlays"] = "figures/overlays.png"
    if metrics_csv is None:
        candidate = Path(checkpoint).resolve().parent.parent / "metrics.csv"
        metrics_csv = candidate if candidate.is_file() else None
    if metrics_csv is not None and Path(metrics_csv).is_file():
        report.training_curves(metrics_csv, out_dir / "figures" / "curves.png")
        figure_paths["curves"] = "figures/curves.png"
    return figure_paths


def evaluate(
    checkpoint: str | Path,
    data_root: str | Path,
    split: str | None,
    out_dir: str | Path,
    *,
    baseline_checkpoint: str | Path | None = None,
    train_split: str | None = TRAINING_SPLITS,
    occlusion: bool = True,
    occlusion_images: int = OCCLUSION_IMAGES,
    occlusion_on: str = "crop",
    max_samples: int | None = None,
    batch_size: int = 32,
    num_workers: int = 0,
    device: str = "cpu",
    metrics_csv: str | Path | None = None,
    figures: bool = True,
    progress: bool = True,
    detections: str | Path | bool | None = None,
    shown_out_dir: str | Path | None = None,
) -> dict:
    """Evaluate ``checkpoint`` on ``split`` of ``data_root``; writes into ``out_dir``
    (``shown_out_dir``, when given, is the folder named in the messages: the final place of a
    staged ``out_dir``).

    ``split`` None is the checkpoint's validation split (``data.val_split``); the category-mean
    baseline is fitted on ``train_split`` (default :data:`TRAINING_SPLITS`: the checkpoint's
    training splits; None: no baseline). Both go through the dataset builders of
    :mod:`glissando.data.registry` with the checkpoint's data settings, so an unknown split is an
    error listing the valid ones. The occlusion study (``occlusion``) runs on
    ``occlusion_images`` random images of ``split`` with the block on the crop or on the full
    frame (``occlusion_on``). Files: ``metrics.json``, ``report.md``, ``report.html``
    (interactive, self-contained: :func:`glissando.pages.report_page`), ``results/*.pkl``
    (official-style per-image results), ``figures/{qualitative,overlays,curves}.png``. Returns
    the metrics dict.

    ``detections`` (NOCS splits): a folder of per-image detection files, or True for the
    distributed Mask R-CNN detections under ``data_root`` (:mod:`glissando.detections`); the
    NOCS mAP is then also computed on predictions from the detected masks (the peers' protocol),
    with its own results pickles in ``results_detections/``. ``max_samples`` then takes whole
    images.
    """
    import torch

    from glissando import pix3d_eval
    from glissando.data.registry import subset
    from glissando.report import model_variant, write_report
    from glissando.train.data import build_dataset, validation_samples
    from glissando.weights import load_training_checkpoint

    start = time.perf_counter()
    out_dir = Path(out_dir)
    model, hparams = load_training_checkpoint(checkpoint)
    if not hparams["train"]:
        raise UserError(f"{checkpoint}: the checkpoint holds no training config to evaluate with")
    data_cfg = evaluation_data_config(hparams, data_root)
    model_config = model.config
    categories = list(hparams["categories"])
    split = split or data_cfg["val_split"]
    if split is None:
        raise UserError(f"{checkpoint}: no validation split in its config; pass a split")
    train_splits = data_cfg["train_splits"] if train_split == TRAINING_SPLITS else [train_split]
    detection_source = _detection_source(detections, data_cfg["dataset"], data_root, split)

    from glissando.data.augment import check_occlusion_frame
    from glissando.data.samples import select_samples, write_sample_list

    check_occlusion_frame(occlusion_on)
    if occlusion_images < 1:
        raise UserError(f"occlusion_images must be >= 1, got {occlusion_images}")

    def load(split_name: str, occ: str | None = None):
        cfg = dict(data_cfg, occlusion=occ, occlusion_on=occlusion_on)
        dataset = build_dataset(cfg, split_name, model_config, training=False)
        if split_name == data_cfg.get("val_split"):
            # The run's validation list (data.val_samples: the ablation protocol's 3 x 200).
            dataset = validation_samples(dataset, cfg)
        if detection_source is not None:
            from glissando.detections import whole_image_subset

            return whole_image_subset(dataset, max_samples, 1234)
        return subset(dataset, max_samples, 1234)

    def say(text: str):
        if progress:
            print(text, flush=True)

    dataset = load(split)
    if len(dataset) == 0:
        raise UserError(f"split {split!r} under {data_root}: no objects to evaluate")
    train_set = None
    if train_split is not None:
        parts = [build_dataset(data_cfg, s, model_config, training=False) for s in train_splits]
        train_set = parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)
    out_dir.mkdir(parents=True, exist_ok=True)
    say(f"evaluate: {len(dataset)} objects of {split} ({data_root})")
    records, skipped = predict_dataset(
        model, dataset, batch_size, num_workers, device, keep_images=64, progress=False
    )
    object_metrics(records)
    is_pix3d = data_cfg["dataset"] == "pix3d"
    if is_pix3d:
        pix3d_eval.add_protocol_chamfer(records)
    present = sorted(
        {r["category"] for r in records},
        key=lambda c: (categories.index(c) if c in categories else len(categories), c),
    )
    methods: dict[str, Mapping] = {"Glissando-Net": aggregate(records, present)}
    maps: dict[str, Mapping | None] = {}
    results = image_results(records)
    write_results_pickles(results, out_dir / "results", split)
    maps["Glissando-Net"] = nocs_map_metrics(results)
    maps["Glissando-Net (GT scale)"] = nocs_map_metrics(image_results(records, gt_scale=True))
    detection_section = None
    if detection_source is not None:
        say(f"evaluate: detections of {detection_source.folder}")
        detection_section = _evaluate_detections(
            model, hparams, dataset, records, detection_source, out_dir, split, batch_size, device
        )

    if baseline_checkpoint is not None:
        say(f"evaluate: baseline checkpoint {baseline_checkpoint}")
        other, other_hparams = load_training_checkpoint(baseline_checkpoint)
        other_records, _ = predict_dataset(other, dataset, batch_size, num_workers, device)
        object_metrics(other_records)
        if is_pix3d:
            pix3d_eval.add_protocol_chamfer(other_records)
        label = "baseline: " + str(
            other_hparams["train"].get("name", Path(baseline_checkpoint).stem)
        )
        methods[label] = aggregate(other_records, present)
        maps[label] = nocs_map_metrics(image_results(other_records))

    if train_set is not None and len(train_set):
        say(f"evaluate: fitting the category-mean baseline on {', '.join(train_splits)}")
        mean_records = category_mean_records(train_set, records)
        if is_pix3d:
            pix3d_eval.add_protocol_chamfer(mean_records)
        methods["category mean (medoid shape, mean pose)"] = aggregate(mean_records, present)
        maps["category mean (medoid shape, mean pose)"] = nocs_map_metrics(
            image_results(mean_records)
        )

    occlusion_rows: dict[str, Mapping] = {}
    occlusion_info = None
    if occlusion:
        plain = build_dataset(dict(data_cfg, occlusion=None), split, model_config, training=False)
        chosen, listed = occlusion_samples(plain, split, occlusion_images, OCCLUSION_SEED)
        occlusion_info = {
            "images": occlusion_images,
            "objects": len(chosen),
            "block_on": occlusion_on,
            "seed": OCCLUSION_SEED,
        }
        if listed is not None:
            write_sample_list(out_dir / "occlusion_images.json", listed)
            occlusion_info["images_drawn"] = len({e["image"] for e in listed["samples"]})
            occlusion_info["sample_list"] = "occlusion_images.json"

        def load_occluded(where):
            dataset = build_dataset(
                dict(data_cfg, occlusion=where, occlusion_on=occlusion_on),
                split,
                model_config,
                training=False,
            )
            if listed is not None:
                dataset = select_samples(dataset, listed, where="occlusion images")
            else:
                dataset = torch.utils.data.Subset(dataset, chosen.indices)
            return subset(dataset, max_samples, 1234)

        occlusion_rows = _occlusion_study(
            model, load_occluded, present, batch_size, num_workers, device, say
        )

    figure_paths: dict[str, str] = {}
    if figures:
        say("evaluate: figures")
        figure_paths = _write_figures(records, out_dir, checkpoint, metrics_csv)

    summary = {
        "checkpoint": str(checkpoint),
        "data": str(data_root),
        "split": split,
        "objects": len(records),
        "skipped": skipped,
        "seconds": time.perf_counter() - start,
        "model_variant": model_variant(model_config),
        "dropped": _dropped(dataset),
    }
    pix3d_table = None
    if is_pix3d:
        pix3d_table = pix3d_eval.table4(
            methods,
            split,
            train_splits=train_splits if train_set is not None else (),
            predicted_points=int(records[0]["pred_points"].shape[0]) if records else None,
            ground_truth_points=(
                int(records[0]["points"].shape[0]) if records and "points" in records[0] else None
            ),
        )
    metrics_out = {
        "summary": summary,
        "conventions": {
            "chamfer_x1000": "squared NN distances, mean per direction, two directions summed, "
            "canonical NOCS-normalised shapes, x1000",
            "overall": "mean over categories",
            "rotation": "symmetric categories and hidden-handle mugs: angle between y axes",
            "gt_scale": "APP and mAP recomputed with the ground-truth scale",
        },
        "methods": methods,
        "nocs_map": maps,
        "occlusion": occlusion_rows or None,
        "occlusion_protocol": occlusion_info,
        "figures": figure_paths,
    }
    if pix3d_table is not None:
        metrics_out["pix3d_table4"] = pix3d_table
    if detection_section is not None:
        metrics_out["detections"] = detection_section
    metrics_out = _plain(metrics_out)
    (out_dir / "metrics.json").write_text(json.dumps(metrics_out, indent=2))
    write_report(
        out_dir,
        summary,
        methods,
        present,
        maps,
        occlusion_rows or None,
        figure_paths,
        pix3d=metrics_out.get("pix3d_table4"),
        detections=metrics_out.get("detections"),
        occlusion_protocol=occlusion_info,
    )
    from glissando.pages import write_report_page

    samples = _figure_items(records, 6) if figures else []
    write_report_page(out_dir / "report.html", out_dir / "report.md", records, present, samples)
    shown = Path(shown_out_dir) if shown_out_dir is not None else out_dir
    say(f"evaluate: wrote {shown / 'report.md'}, report.html and {shown / 'metrics.json'}")
    return metrics_out
