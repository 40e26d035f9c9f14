"""Evaluation of a checkpoint over a split: the steps of the paper's protocols, in order.

:func:`evaluate` loads the checkpoint, builds the split, and runs each step from its own module
of :mod:`glissando.evaluation`:

1. :mod:`~glissando.evaluation.ground_truth_masks`: the paper's protocol (crops from the
   ground-truth masks): :mod:`~glissando.evaluation.inference` runs the model,
   :mod:`~glissando.evaluation.records` scores each object and aggregates per category,
   :mod:`~glissando.evaluation.results` writes the official results pickles
   (``results/results_<split>_<image>.pkl``) and computes the NOCS mAP from them;
2. :mod:`~glissando.evaluation.detections` (``detections``, NOCS splits): the peers' protocol on
   a Mask R-CNN detection set, false positives included, with its own pickles in
   ``results_detections/``;
3. other methods on the same objects: a second checkpoint (``--baseline``, e.g.
   Glissando-Net*) and :mod:`~glissando.evaluation.baseline`, the category mean;
4. :mod:`~glissando.evaluation.occlusion`: the occlusion study (paper Table 7);
5. :mod:`~glissando.evaluation.figures`, :mod:`~glissando.evaluation.report` and
   :mod:`~glissando.evaluation.pages`: the figures, ``report.md`` and ``report.html``, beside
   ``metrics.json``.

Pix3D (paper Table 4): also ``pix3d_chamfer_x1000``, the Total3D-comparable Chamfer protocol of
:mod:`glissando.evaluation.pix3d`, tabled per category in the paper's order with the paper's rows
beside ours (S1 or S2 by the split).

Baselines in the same report: **category mean** (per category, the *medoid* training shape, i.e. the
training instance with the lowest mean Chamfer to the other training instances, with the chordal
mean rotation, the mean log scale and the mean translation in the crop parameterisation of the
training split: centre offset from the crop centre in crop sides and metric crop width at the
object, ``z W / f``) and, when given, a second checkpoint (``--baseline``, e.g. Glissando-Net*).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from glissando.errors import UserError
from glissando.evaluation import detections as detections_protocol
from glissando.evaluation import ground_truth_masks, pix3d
from glissando.evaluation.baseline import category_mean_records
from glissando.evaluation.figures import figure_records, write_figures
from glissando.evaluation.ground_truth_masks import MODEL_LABEL
from glissando.evaluation.occlusion import OCCLUSION_IMAGES, occlusion_study
from glissando.evaluation.pages import write_report_page
from glissando.evaluation.records import json_ready, size_depth_bound
from glissando.evaluation.report import model_variant, write_report
from glissando.synth.generate import is_generated_dataset

#: ``evaluate(train_split=...)``: fit the category-mean baseline on the checkpoint's own
#: training splits (``data.train_splits`` of its config).
TRAINING_SPLITS = "training"
#: The category-mean baseline's name in the tables.
BASELINE_NAME = "category mean (medoid shape, mean pose)"
#: The ``conventions`` section of metrics.json.
CONVENTIONS = {
    "chamfer_x1000": "squared NN distances, mean per direction, two directions summed, "
    "canonical NOCS-normalised shapes, x1000",
    "overall": "mean over categories",
    "rotation": "symmetric categories and hidden-handle mugs: angle between y axes",
    "gt_scale": "APP and mAP recomputed with the ground-truth scale",
}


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


def dropped_samples(dataset) -> dict[str, int]:
    """What the loaders under ``dataset`` left out, per reason (known bad samples, filters)."""
    from collections import Counter

    from glissando.data.registry import base_datasets

    total: Counter = Counter()
    for part in base_datasets(dataset):
        total.update(dict(getattr(part, "dropped", {}) or {}))
    return dict(total)


def loader_problems(dataset) -> list[dict[str, str]]:
    """What the loaders under ``dataset`` reported as bad, one ``{"file", "reason"}`` each (an
    object whose files are bad is not in the dataset, so it is not evaluated)."""
    from glissando.data.registry import base_datasets

    return [
        {"file": str(p["file"]), "reason": str(p["reason"])}
        for part in base_datasets(dataset)
        for p in getattr(part, "problems", []) or []
    ]


def evaluated_objects(
    data_cfg: Mapping,
    split: str,
    model_config,
    *,
    occlusion_on: str,
    max_samples: int | None,
    whole_images: bool,
):
    """The objects of ``split`` that are evaluated: the split's dataset without the loaders'
    training-only filters (every visible object, as the official NOCS evaluation scores them;
    :attr:`glissando.data.options.DatasetOptions.training_filters`), restricted to the run's
    validation list (``data.val_samples``) when ``split`` is its validation split, then up to
    ``max_samples`` of it (whole images with ``whole_images``: the detection protocol)."""
    from glissando.data.registry import subset
    from glissando.train.data import build_dataset, validation_samples

    cfg = dict(data_cfg, occlusion=None, occlusion_on=occlusion_on)
    dataset = build_dataset(cfg, split, model_config, training=False, training_filters=False)
    if split == data_cfg.get("val_split"):
        # The run's validation list (data.val_samples: the ablation protocol's 3 x 200).
        dataset = validation_samples(dataset, cfg)
    if whole_images:
        return detections_protocol.whole_image_subset(dataset, max_samples, 1234)
    return subset(dataset, max_samples, 1234)


def training_objects(data_cfg: Mapping, train_splits: Sequence[str], model_config):
    """The training splits the category-mean baseline is fitted on, as one dataset."""
    import torch

    from glissando.train.data import build_dataset

    parts = [build_dataset(data_cfg, s, model_config, training=False) for s in train_splits]
    return parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)


def second_checkpoint_scores(
    checkpoint: str | Path, dataset, present: Sequence[str], *, is_pix3d: bool, scoring: Mapping
) -> tuple[str, dict, dict | None]:
    """``(label, aggregate, NOCS mAP)`` of another checkpoint (``--baseline``) on the same
    objects; the label is ``"baseline: <its run name>"``."""
    from glissando.weights import load_training_checkpoint

    other, other_hparams = load_training_checkpoint(checkpoint)
    records, _ = ground_truth_masks.predict_and_score(other, dataset, is_pix3d=is_pix3d, **scoring)
    label = "baseline: " + str(other_hparams["train"].get("name", Path(checkpoint).stem))
    return (label, *ground_truth_masks.method_scores(records, present))


def category_mean_scores(
    train_set, records: Sequence[Mapping[str, Any]], present: Sequence[str], is_pix3d: bool
) -> tuple[dict, dict | None]:
    """``(aggregate, NOCS mAP)`` of the category-mean baseline fitted on ``train_set``, on the
    objects of ``records``."""
    mean_records = category_mean_records(train_set, records)
    if is_pix3d:
        pix3d.add_protocol_chamfer(mean_records)
    return ground_truth_masks.method_scores(mean_records, present)


def pix3d_section(
    methods: Mapping[str, Mapping],
    split: str,
    records: Sequence[Mapping[str, Any]],
    train_splits: Sequence[str],
) -> dict:
    """The ``pix3d_table4`` section of metrics.json (:func:`glissando.evaluation.pix3d.table4`)
    with the point counts of the evaluated clouds."""
    return pix3d.table4(
        methods,
        split,
        train_splits=train_splits,
        predicted_points=int(records[0]["pred_points"].shape[0]) if records else None,
        ground_truth_points=(
            int(records[0]["points"].shape[0]) if records and "points" in records[0] else None
        ),
    )


def metrics_document(
    summary: Mapping,
    methods: Mapping,
    maps: Mapping,
    occlusion_rows: Mapping,
    occlusion_info: Mapping | None,
    figure_paths: Mapping,
    pix3d_table: Mapping | None,
    detection_section: Mapping | None,
    bound: Mapping | None = None,
) -> dict:
    """The content of ``metrics.json``, JSON-ready (:func:`glissando.evaluation.records.
    json_ready`): the sections in their order, the optional ones only when present."""
    document = {
        "summary": summary,
        "conventions": CONVENTIONS,
        "methods": methods,
        "nocs_map": maps,
        "occlusion": occlusion_rows or None,
        "occlusion_protocol": occlusion_info,
        "figures": figure_paths,
    }
    if pix3d_table is not None:
        document["pix3d_table4"] = pix3d_table
    if detection_section is not None:
        document["detections"] = detection_section
    if bound is not None:
        document["size_depth_bound"] = bound
    return json_ready(document)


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
    (interactive, self-contained: :func:`glissando.evaluation.pages.report_page`), ``results/*.pkl``
    (official-style per-image results), ``figures/{qualitative,overlays,curves}.png``. Returns
    the metrics dict.

    ``detections`` (NOCS splits): a folder of per-image detection files, or True for the
    distributed Mask R-CNN detections under ``data_root``
    (:mod:`glissando.evaluation.detections`); the NOCS mAP is then also computed on predictions
    from the detected masks (the peers' protocol), with its own results pickles in
    ``results_detections/``. ``max_samples`` then takes whole
    images.
    """
    from glissando.data.augment import check_occlusion_frame
    from glissando.weights import load_training_checkpoint

    start = time.perf_counter()
    out_dir = Path(out_dir)
    model, hparams = load_training_checkpoint(checkpoint)
    if not hparams["train"]:
        raise UserError(f"{checkpoint}: the checkpoint holds no training config to evaluate with")
    data_cfg = evaluation_data_config(hparams, data_root)
    model_config = model.config
    split = split or data_cfg["val_split"]
    if split is None:
        raise UserError(f"{checkpoint}: no validation split in its config; pass a split")
    train_splits = data_cfg["train_splits"] if train_split == TRAINING_SPLITS else [train_split]
    source = detections_protocol.detection_source(detections, data_cfg["dataset"], data_root, split)
    check_occlusion_frame(occlusion_on)
    if occlusion_images < 1:
        raise UserError(f"occlusion_images must be >= 1, got {occlusion_images}")

    def say(text: str):
        if progress:
            print(text, flush=True)

    dataset = evaluated_objects(
        data_cfg,
        split,
        model_config,
        occlusion_on=occlusion_on,
        max_samples=max_samples,
        whole_images=source is not None,
    )
    if len(dataset) == 0:
        raise UserError(f"split {split!r} under {data_root}: no objects to evaluate")
    train_set = None
    if train_split is not None:
        train_set = training_objects(data_cfg, train_splits, model_config)
    out_dir.mkdir(parents=True, exist_ok=True)
    say(f"evaluate: {len(dataset)} objects of {split} ({data_root})")
    is_pix3d = data_cfg["dataset"] == "pix3d"
    scoring = dict(batch_size=batch_size, num_workers=num_workers, device=device)

    # 1. The paper's protocol: crops from the ground-truth masks.
    records, skipped = ground_truth_masks.predict_and_score(
        model, dataset, is_pix3d=is_pix3d, keep_images=64, **scoring
    )
    present = ground_truth_masks.present_categories(records, hparams["categories"])
    methods: dict[str, Mapping] = {}
    maps: dict[str, Mapping | None] = {}
    methods[MODEL_LABEL], model_maps = ground_truth_masks.model_scores(
        records, present, out_dir, split
    )
    maps.update(model_maps)

    # 2. The peers' protocol: crops from the detections.
    detection_section = None
    if source is not None:
        say(f"evaluate: detections of {source.folder}")
        detection_section = detections_protocol.detection_section(
            model, hparams, dataset, records, source, out_dir, split, batch_size, device
        )

    # 3. Other methods on the same objects: a second checkpoint, the category-mean baseline.
    if baseline_checkpoint is not None:
        say(f"evaluate: baseline checkpoint {baseline_checkpoint}")
        label, methods[label], maps[label] = second_checkpoint_scores(
            baseline_checkpoint, dataset, present, is_pix3d=is_pix3d, scoring=scoring
        )
    if train_set is not None and len(train_set):
        say(f"evaluate: fitting the category-mean baseline on {', '.join(train_splits)}")
        methods[BASELINE_NAME], maps[BASELINE_NAME] = category_mean_scores(
            train_set, records, present, is_pix3d
        )

    # 4. The occlusion study (paper Table 7).
    occlusion_rows: dict[str, Mapping] = {}
    occlusion_info = None
    if occlusion:
        occlusion_rows, occlusion_info = occlusion_study(
            model,
            data_cfg,
            split,
            model_config,
            present,
            out_dir,
            occlusion_images=occlusion_images,
            occlusion_on=occlusion_on,
            max_samples=max_samples,
            say=say,
            **scoring,
        )

    # 5. Figures, metrics.json, report.md and report.html.
    figure_paths: dict[str, str] = {}
    if figures:
        say("evaluate: figures")
        figure_paths = write_figures(records, out_dir, checkpoint, metrics_csv)
    summary = {
        "checkpoint": str(checkpoint),
        "data": str(data_root),
        "split": split,
        "objects": len(records),
        "skipped": skipped,
        "seconds": time.perf_counter() - start,
        "model_variant": model_variant(model_config),
        "dropped": dropped_samples(dataset),
        "problems": loader_problems(dataset),
    }
    pix3d_table = None
    if is_pix3d:
        fitted_on = train_splits if train_set is not None else ()
        pix3d_table = pix3d_section(methods, split, records, fitted_on)
    bound = None
    if is_generated_dataset(data_root) and not is_pix3d:
        # Generated data: what a masked crop can reveal of the size and depth, beside them.
        bound = size_depth_bound(records, present)
    metrics_out = metrics_document(
        summary,
        methods,
        maps,
        occlusion_rows,
        occlusion_info,
        figure_paths,
        pix3d_table,
        detection_section,
        bound,
    )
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
        bound=bound,
    )
    samples = figure_records(records, 6) if figures else []
    write_report_page(out_dir / "report.html", out_dir / "report.md", records, present, samples)
    shown = Path(shown_out_dir) if shown_out_dir is not None else out_dir
    say(f"evaluate: wrote {shown / 'report.md'}, report.html and {shown / 'metrics.json'}")
    return metrics_out
