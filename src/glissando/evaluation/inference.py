"""Running a model over a split: one record per object, the network's outputs beside the ground
truth (the evaluation's only contact with the model; it computes no metric).

Inference follows the paper: the point encoder is never run (z = 0, no point cloud, no pose in).
The records' layout is that of :mod:`glissando.evaluation.records`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

#: What `predict_dataset` takes from the network (the rest of a record is ground truth).
PREDICTION_KEYS = ("pred_points", "R_pred", "t_pred", "s_pred", "category_pred_id")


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
