"""The paper's protocol: every object cropped with its ground-truth mask, one prediction per
object (score 1), scored per object, per category and with the NOCS mAP of its results pickles.

Every method of the report goes through the same scoring (:func:`score_records`,
:func:`method_scores`): the model, a second checkpoint and the category-mean baseline
(:mod:`glissando.evaluation.baseline`). On Pix3D the records also get the Table 4 Chamfer of
:mod:`glissando.evaluation.pix3d`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from glissando.evaluation import pix3d
from glissando.evaluation.inference import predict_dataset
from glissando.evaluation.records import aggregate, object_metrics
from glissando.evaluation.results import image_results, nocs_map_metrics, write_results_pickles

#: The name of the evaluated checkpoint in the tables (its method row and mAP rows).
MODEL_LABEL = "Glissando-Net"


def score_records(records: list[dict[str, Any]], is_pix3d: bool) -> None:
    """The per-object metrics of :func:`glissando.evaluation.records.object_metrics` (in place),
    and on Pix3D (``is_pix3d``) the Table 4 Chamfer too."""
    object_metrics(records)
    if is_pix3d:
        pix3d.add_protocol_chamfer(records)


def predict_and_score(
    model,
    dataset,
    *,
    is_pix3d: bool,
    batch_size: int,
    num_workers: int,
    device: str,
    keep_images: int = 0,
) -> tuple[list[dict[str, Any]], int]:
    """``(records, skipped)`` of :func:`glissando.evaluation.inference.predict_dataset` over
    ``dataset``, scored by :func:`score_records`."""
    records, skipped = predict_dataset(
        model, dataset, batch_size, num_workers, device, keep_images=keep_images, progress=False
    )
    score_records(records, is_pix3d)
    return records, skipped


def present_categories(records: Sequence[Mapping[str, Any]], categories: Sequence[str]) -> list:
    """The categories of ``records``, in the order of ``categories`` (the model's), then any other
    by name: the tables' columns."""
    categories = list(categories)
    return sorted(
        {r["category"] for r in records},
        key=lambda c: (categories.index(c) if c in categories else len(categories), c),
    )


def method_scores(
    records: Sequence[Mapping[str, Any]], present: Sequence[str]
) -> tuple[dict, dict | None]:
    """One method's ``(aggregate, NOCS mAP)`` over its scored records: the per-category table
    of :func:`glissando.evaluation.records.aggregate` and
    :func:`glissando.evaluation.results.nocs_map_metrics` of its per-image results."""
    return aggregate(records, present), nocs_map_metrics(image_results(records))


def model_scores(
    records: Sequence[Mapping[str, Any]], present: Sequence[str], out_dir: Path, split: str
) -> tuple[dict, dict[str, dict | None]]:
    """The evaluated model's ``(aggregate, {label: NOCS mAP})``, with the mAP again under the
    ground-truth scale (``"Glissando-Net (GT scale)"``); its results pickles are written to
    ``out_dir/results`` (``results_<split>_<image>.pkl``)."""
    results = image_results(records)
    write_results_pickles(results, out_dir / "results", split)
    maps = {
        MODEL_LABEL: nocs_map_metrics(results),
        f"{MODEL_LABEL} (GT scale)": nocs_map_metrics(image_results(records, gt_scale=True)),
    }
    return aggregate(records, present), maps
