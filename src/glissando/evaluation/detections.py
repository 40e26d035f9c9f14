"""Evaluation on detections: the REAL275 / CAMERA protocol of the NOCS peers (SPD, OLD-Net, ...).

The paper crops every object with its ground-truth mask (``glissando evaluate``'s first protocol).
The methods it is compared with on the NOCS mAP crop the masks of the Mask R-CNN detections that
NOCS and Object-DeformNet (SPD) distribute (docs/formats.md 1.6b): every detection, false positives
included, becomes one prediction with the detector's class and score, and
:func:`glissando.evaluation.nocs_map.nocs_map` matches the predictions to the ground truth by 3D
IoU as the official code does, so missed objects, wrong classes and false positives all count.

Detection files, one per image, in a folder (docs/evaluation.md, "Detections"):

- SPD / NOCS Mask R-CNN results pickles ``results_<subset>_<scene>_<image>.pkl`` (``subset``
  ``test`` or ``val``) holding ``class_ids (N,)`` (NOCS class ids 1..6), ``rois (N, 4)`` as
  ``[y1, x1, y2, x2]``, ``scores (N,)`` and ``masks`` bool ``(H, W, N)``, read with the restricted
  unpickler of :mod:`glissando.io_pickle`; ``glissando data add ROOT deformnet_eval.zip`` puts
  them in ``ROOT/mrcnn_results/{real_test,val}`` (:func:`default_folder`);
- or COCO-style detection files ``<scene>_<image>.json`` in the format ``glissando predict
  --detections`` reads (:func:`glissando.predict_io.read_detections`), each detection with a
  ``segmentation`` (the crop comes from the mask), a ``category_id`` (NOCS class id) or a
  ``category`` name, and a ``score`` (1 when absent).

Crops are made from each detected mask exactly as :class:`glissando.predict.Predictor` makes them
(the loader's square box with margin 0.1; the background masked out for a model trained on masked
crops), and the detected class is the category given to a model that takes one as input.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando.categories import NOCS_CATEGORIES
from glissando.errors import UserError
from glissando.evaluation.records import records_by_image
from glissando.evaluation.results import (
    cloud_extents,
    ground_truth_arrays,
    nocs_map_metrics,
    srt_matrix,
    write_results_pickles,
    yxyx_box,
)
from glissando.predict_io import Detection

#: NOCS split -> the folder under the dataset root where ``glissando data add`` puts SPD's
#: Mask R-CNN detections of that split.
DEFAULT_FOLDERS = {"real_test": "mrcnn_results/real_test", "camera_val": "mrcnn_results/val"}
#: The two file formats of a detections folder.
FORMATS = ("mrcnn_pickle", "json")
_WHERE_FROM = (
    "SPD's deformnet_eval.zip, put in place with `glissando data add ROOT deformnet_eval.zip` "
    "(docs/data.md, 'Mask R-CNN detections')"
)


def default_folder(root: str | Path, split: str) -> Path:
    """``ROOT/mrcnn_results/<real_test|val>`` for ``split`` (``UserError`` when the split has no
    distributed detections or the folder is missing)."""
    if split not in DEFAULT_FOLDERS:
        raise UserError(
            f"--detections without a path: no distributed Mask R-CNN detections for split "
            f"{split!r} (only {', '.join(DEFAULT_FOLDERS)}); pass the folder of detection files"
        )
    folder = Path(root) / DEFAULT_FOLDERS[split]
    if not folder.is_dir():
        raise UserError(f"{folder}: no Mask R-CNN detections found; they come from {_WHERE_FROM}")
    return folder


def image_key(image_id: str) -> str:
    """``<scene>_<image>`` of a NOCS image id (``Real/test/scene_1/0000`` -> ``scene_1_0000``):
    the part of a detection file's name that names its image."""
    scene, name = str(image_id).split("/")[-2:]
    return f"{scene}_{name}"


@dataclasses.dataclass(frozen=True)
class DetectionFolder:
    """A folder of per-image detection files: its ``format`` (:data:`FORMATS`) and
    ``files`` (image key -> file)."""

    folder: Path
    format: str
    files: Mapping[str, Path]


def open_folder(path: str | Path) -> DetectionFolder:
    """Index a detections folder (module docstring); ``UserError`` naming the folder when it is
    missing, holds no detection file or mixes the two formats."""
    folder = Path(path)
    if not folder.is_dir():
        raise UserError(f"--detections {folder}: folder not found")
    pickles = sorted(folder.glob("results_*.pkl"))
    jsons = sorted(folder.glob("*.json"))
    if pickles and jsons:
        raise UserError(
            f"--detections {folder}: holds both results_*.pkl and *.json files; keep one format"
        )
    if pickles:
        files = {}
        for path in pickles:
            # results_<subset>_<scene>_<image>: drop "results_" and the subset.
            _, _, key = path.stem[len("results_") :].partition("_")
            files[key] = path
        return DetectionFolder(folder, "mrcnn_pickle", files)
    if jsons:
        return DetectionFolder(folder, "json", {path.stem: path for path in jsons})
    raise UserError(
        f"--detections {folder}: no detection files (results_<subset>_<scene>_<image>.pkl "
        "Mask R-CNN pickles or <scene>_<image>.json detection files)"
    )


def read_mrcnn_pickle(path: str | Path, image_hw: tuple[int, int]) -> list[Detection]:
    """The detections of an SPD / NOCS Mask R-CNN results pickle (module docstring), one
    :class:`~glissando.predict_io.Detection` each (``box``: the ``rois`` entry as pixel-edge
    ``(x0, y0, x1, y1)``, ``mask (H, W)`` bool, ``category_id``, ``score``). ``UserError`` naming
    the file for a missing key or inconsistent shapes."""
    from glissando.io_pickle import restricted_load

    path = Path(path)
    data = restricted_load(path)
    if not isinstance(data, Mapping):
        raise UserError(f"{path}: expected a dict of Mask R-CNN results, got {type(data).__name__}")
    missing = [k for k in ("class_ids", "rois", "scores", "masks") if k not in data]
    if missing:
        raise UserError(f"{path}: missing keys {missing} (class_ids, rois, scores, masks)")
    try:
        class_ids = np.asarray(data["class_ids"]).reshape(-1).astype(np.int64)
        rois = np.asarray(data["rois"], dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(data["scores"], dtype=np.float64).reshape(-1)
        masks = np.asarray(data["masks"])
    except (TypeError, ValueError) as err:
        raise UserError(f"{path}: malformed Mask R-CNN results ({err})") from err
    count = len(class_ids)
    if count == 0:
        return []
    if masks.ndim == 2 and count == 1:
        masks = masks[:, :, None]
    if masks.shape != (*image_hw, count):
        raise UserError(
            f"{path}: masks have shape {masks.shape}, expected (H, W, N) = "
            f"({image_hw[0]}, {image_hw[1]}, {count}) for the image and its {count} detections"
        )
    if len(rois) != count or len(scores) != count:
        raise UserError(
            f"{path}: {count} class_ids, {len(rois)} rois and {len(scores)} scores differ in number"
        )
    return [
        Detection(
            box=np.array([rois[i, 1] - 0.5, rois[i, 0] - 0.5, rois[i, 3] - 0.5, rois[i, 2] - 0.5]),
            mask=masks[:, :, i].astype(bool),
            category_id=int(class_ids[i]),
            score=float(scores[i]),
        )
        for i in range(count)
    ]


def read_image_detections(
    source: DetectionFolder, path: Path, image_hw: tuple[int, int]
) -> list[Detection]:
    """The detections of one file of ``source`` (``UserError`` naming the file when bad)."""
    if source.format == "mrcnn_pickle":
        return read_mrcnn_pickle(path, image_hw)
    from glissando.predict_io import read_detections

    detections = read_detections(path, image_hw)
    for i, detection in enumerate(detections):
        if detection.category_id is None and detection.category is not None:
            if detection.category not in NOCS_CATEGORIES:
                raise UserError(
                    f"{path}: detection {i}: category {detection.category!r} is not one of "
                    f"{', '.join(NOCS_CATEGORIES)}"
                )
            detection.category_id = NOCS_CATEGORIES.index(detection.category) + 1
        if detection.category_id is None:
            raise UserError(f"{path}: detection {i}: needs a 'category_id' or a 'category'")
        if detection.score is None:
            detection.score = 1.0
    return detections


def whole_image_subset(dataset, max_samples: int | None, seed: int):
    """All objects of randomly chosen images, up to about ``max_samples`` objects (whole images:
    every ground-truth object of an evaluated image must be there for the detections to be
    matched against). The images come in a fixed permutation of ``seed``; all when None."""
    if max_samples is None or max_samples >= len(dataset):
        return dataset
    import torch

    images: dict[str, list[int]] = {}
    for index, record in enumerate(dataset.records):
        images.setdefault(record["image"], []).append(index)
    names = sorted(images)
    order = torch.randperm(len(names), generator=torch.Generator().manual_seed(seed)).tolist()
    chosen: list[int] = []
    for position in order:
        if len(chosen) >= max_samples:
            break
        chosen.extend(images[names[position]])
    return torch.utils.data.Subset(dataset, sorted(chosen))


#: Why a detection file is not read: its image is in the split but not evaluated, or has no
#: ground truth there.
NOT_EVALUATED_SUBSET = "image not among the evaluated ones (--max-samples or data.val_samples)"
NOT_EVALUATED_NO_TRUTH = (
    "no ground-truth object of this image in the split (not in the split, or every object left "
    "out: summary.dropped and summary.problems)"
)


def _unpredictable(detection: Detection, model_categories, needs_category: bool) -> str | None:
    """Why ``detection`` cannot be predicted, or None when it can."""
    if detection.mask is None:
        return "detections without a mask"
    if not detection.mask.any():
        return "detections with an empty mask"
    if not 1 <= int(detection.category_id) <= len(NOCS_CATEGORIES):
        return "detections with a class id outside 1..6"
    if needs_category and NOCS_CATEGORIES[detection.category_id - 1] not in model_categories:
        return "detections of a class the model takes no input for"
    return None


def detection_results(
    predictor,
    records: Sequence[Mapping[str, Any]],
    images: Mapping[str, tuple[Path, np.ndarray]],
    source: DetectionFolder,
    progress: bool = False,
    split_images: Collection[str] | None = None,
) -> tuple[list[dict], dict[str, Any]]:
    """Predict every detection of the images of ``records`` and pair it with their ground truth.

    Every detection read is predicted (whatever the size of its box: the crop is resized to the
    model's input) or listed in ``not_predicted`` with the reason.

    Args:
        predictor: a :class:`glissando.predict.Predictor` (anything with its ``predict(image, K,
            masks=..., categories=..., scores=...)`` and ``categories``).
        records: the ground-truth-mask evaluation's records (:func:`glissando.evaluation.
            inference.predict_dataset`): the ground truth of each image (every object of the image).
        images: ``{image_id: (colour image path, K (3, 3))}``.
        source: the detections (:func:`open_folder`).
        split_images: the image ids of the whole split (before ``--max-samples``), to say why a
            detection file is not read; None: the images of ``records``.
    Returns:
        ``(results, counts)``: one dict per image in the official results-pickle layout
        (:func:`glissando.evaluation.results.image_results`'s keys; one prediction per usable
        detection with the detector's class and score; ``pred_bboxes`` the crop boxes
        [y1,x1,y2,x2]) and ``{"images", "files", "detections", "predicted", "left_out":
        {reason: n}, "not_predicted": [{"file", "image", "detection", "reason"}], "bad_files":
        [{"file", "reason"}], "files_not_evaluated": [{"file", "image", "reason"}]}``:
        ``files`` counts the folder's detection files, ``detections`` the detections in the files
        of the evaluated images (``predicted`` + ``len(not_predicted)``; ``detection`` is the
        index in its file), ``files_not_evaluated`` the files of other images (not read). An
        image whose file is missing or bad keeps its ground truth with no prediction (its objects
        count as missed) and is counted.
    """
    from glissando.predict_inputs import load_image

    model_categories = list(getattr(predictor, "categories", []) or [])
    needs_category = bool(getattr(getattr(predictor, "config", None), "category_input", False))
    left_out: Counter = Counter()
    not_predicted: list[dict[str, Any]] = []
    bad_files: list[dict[str, str]] = []
    results = []
    total = predicted = 0
    grouped = records_by_image(records)
    for number, (image_id, rows) in enumerate(grouped.items()):
        image_path, K = images[image_id]
        pixels = load_image(image_path, str(image_path))
        image_hw = pixels.shape[:2]
        detections: list[Detection] = []
        path = source.files.get(image_key(image_id))
        if path is None:
            left_out["images without a detection file (their objects count as missed)"] += 1
        else:
            try:
                detections = read_image_detections(source, path, image_hw)
            except UserError as err:
                bad_files.append({"file": str(path), "reason": str(err)})
                left_out["images with a bad detection file (their objects count as missed)"] += 1
        total += len(detections)
        usable = []
        for index, detection in enumerate(detections):
            reason = _unpredictable(detection, model_categories, needs_category)
            if reason is None:
                usable.append(detection)
                continue
            left_out[reason] += 1
            not_predicted.append(
                {"file": str(path), "image": image_id, "detection": index, "reason": reason}
            )
        predictions = []
        if usable:
            predictions = predictor.predict(
                pixels,
                K,
                masks=[d.mask for d in usable],
                categories=[NOCS_CATEGORIES[d.category_id - 1] for d in usable],
                scores=[d.score for d in usable],
            )
        predicted += len(predictions)
        truth = ground_truth_arrays(rows)
        results.append(
            {
                "image_id": image_id,
                "image_path": image_id,
                **truth,
                "pred_class_ids": np.array([d.category_id for d in usable], dtype=np.int64),
                "pred_RTs": np.stack([srt_matrix(p.s, p.R, p.t) for p in predictions])
                if predictions
                else np.zeros((0, 4, 4)),
                "pred_scales": np.stack([cloud_extents(p.points_canonical) for p in predictions])
                if predictions
                else np.zeros((0, 3)),
                "pred_scores": np.array([d.score for d in usable], dtype=np.float64),
                "pred_bboxes": np.array(
                    [yxyx_box(p.crop_box) for p in predictions], dtype=np.float64
                ).reshape(-1, 4),
            }
        )
        if progress and (number + 1) % 50 == 0:
            print(f"    detections: {number + 1}/{len(grouped)} images", flush=True)
    evaluated = {image_key(image_id) for image_id in grouped}
    in_split = {image_key(i) for i in (grouped if split_images is None else split_images)}
    files_not_evaluated = [
        {
            "file": str(path),
            "image": key,
            "reason": NOT_EVALUATED_SUBSET if key in in_split else NOT_EVALUATED_NO_TRUTH,
        }
        for key, path in sorted(source.files.items())
        if key not in evaluated
    ]
    counts = {
        "images": len(results),
        "files": len(source.files),
        "detections": total,
        "predicted": predicted,
        "left_out": dict(left_out),
        "not_predicted": not_predicted,
        "bad_files": bad_files,
        "files_not_evaluated": files_not_evaluated,
    }
    return results, counts


def detection_source(detections, dataset_name: str, data_root, split: str):
    """The :class:`DetectionFolder` of ``evaluate(detections=...)`` (None
    when not asked for), resolved before anything is written."""
    if detections is None or detections is False:
        return None
    if dataset_name != "nocs":
        raise UserError(
            f"--detections: detection-based evaluation is the NOCS (REAL275 / CAMERA) protocol; "
            f"this checkpoint's dataset is {dataset_name}"
        )
    folder = default_folder(data_root, split) if detections is True else detections
    return open_folder(folder)


def detection_section(
    model, hparams, dataset, records, source, out_dir, split, batch_size, device
) -> dict:
    """The detection protocol (this module): per-image results pickles in
    ``out_dir/results_detections`` and the ``detections`` section of metrics.json."""
    from glissando.data.registry import base_datasets
    from glissando.predict import Predictor

    images = {}
    for part in base_datasets(dataset):
        for record in part.records:
            images[record["image"]] = (
                Path(part.root) / f"{record['image']}_color.png",
                np.asarray(record["K"], dtype=np.float64),
            )
    predictor = Predictor(model, hparams, device=device, batch_size=batch_size)
    # ``images`` holds every image of the split (the loaders' records, before --max-samples).
    results, counts = detection_results(predictor, records, images, source, split_images=images)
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
