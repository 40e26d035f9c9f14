"""The category-mean baseline of the evaluation report: what a category's average training object
scores, so that a model's figures can be read against something that knows only the category.

Per category, fitted on a training split: the *medoid* training shape (the training instance with
the lowest mean Chamfer to the other instances of its category), the chordal mean rotation
(symmetric categories' rotations canonicalised first), the mean log scale and the mean
translation in the crop parameterisation of :func:`crop_translation_params` (centre offset from
the crop centre in crop sides and metric crop width at the object, ``z W / f``), decoded in each
test crop with its ``K_crop``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from glissando.errors import UserError
from glissando.evaluation.inference import PREDICTION_KEYS
from glissando.evaluation.records import OBJECT_METRICS, object_metrics

#: The keys of a record that come from the model (dropped from the baseline's records).
MODEL_KEYS = frozenset(("image", *PREDICTION_KEYS, *OBJECT_METRICS))


def chordal_mean(rotations: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius) to the mean of ``(n, 3, 3)`` rotations."""
    U, _, Vt = np.linalg.svd(rotations.mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def crop_translation_params(t: np.ndarray, K_crop: np.ndarray, size_wh: tuple[int, int]):
    """``t (3,)`` m -> ``(dx, dy, log(z W / fx))``: centre offset from the crop centre in crop
    widths / heights and the log metric crop width at the object's depth."""
    W, H = size_wh
    u = K_crop[0, 0] * t[0] / t[2] + K_crop[0, 1] * t[1] / t[2] + K_crop[0, 2]
    v = K_crop[1, 1] * t[1] / t[2] + K_crop[1, 2]
    return np.array(
        [(u - (W - 1) / 2) / W, (v - (H - 1) / 2) / H, math.log(t[2] * W / K_crop[0, 0])]
    )


def decode_crop_translation(params: np.ndarray, K_crop: np.ndarray, size_wh: tuple[int, int]):
    """Inverse of :func:`crop_translation_params` for a given crop: ``(3,)`` metres."""
    W, H = size_wh
    dx, dy, log_width = params
    z = math.exp(log_width) * K_crop[0, 0] / W
    u = (W - 1) / 2 + dx * W
    v = (H - 1) / 2 + dy * H
    ray = np.linalg.solve(np.asarray(K_crop, dtype=np.float64), np.array([u, v, 1.0]))
    return ray * z


class CategoryMeanBaseline:
    """Per category: medoid training shape, chordal-mean rotation, mean log scale, mean crop
    translation parameters (module docstring). Fit on a training split."""

    def __init__(self):
        self.shapes: dict[str, np.ndarray] = {}
        self.rotations: dict[str, np.ndarray] = {}
        self.log_scales: dict[str, float] = {}
        self.crop_params: dict[str, np.ndarray] = {}

    def fit(self, dataset, max_samples: int = 2000, seed: int = 0) -> CategoryMeanBaseline:
        import torch

        from glissando import ops
        from glissando.geometry import canonicalize_symmetric_rotation

        rng = np.random.default_rng(seed)
        order = rng.permutation(len(dataset))[:max_samples]
        poses: dict[str, list] = {}
        clouds: dict[str, dict[str, np.ndarray]] = {}
        for index in order:
            try:
                sample = dataset[int(index)]
            except Exception:  # noqa: BLE001 - a bad training file only removes one sample
                continue
            category = sample["category"]
            R = np.asarray(sample["R"], dtype=np.float64)
            if bool(sample["symmetric"]):
                # The torch path, as the loss canonicalises training targets.
                R = canonicalize_symmetric_rotation(torch.from_numpy(R)).numpy()
            image = sample["image"]
            size = (int(image.shape[-1]), int(image.shape[-2]))
            params = crop_translation_params(
                np.asarray(sample["t"], np.float64), np.asarray(sample["K_crop"], np.float64), size
            )
            poses.setdefault(category, []).append((R, math.log(float(sample["s"])), params))
            if "points" in sample:
                clouds.setdefault(category, {})[str(sample["instance_id"])] = np.asarray(
                    sample["points"], dtype=np.float32
                )
        if not poses:
            raise UserError("category-mean baseline: the training split yielded no samples")
        for category, rows in poses.items():
            self.rotations[category] = chordal_mean(np.stack([r[0] for r in rows]))
            self.log_scales[category] = float(np.mean([r[1] for r in rows]))
            self.crop_params[category] = np.mean(np.stack([r[2] for r in rows]), axis=0)
        for category, by_instance in clouds.items():
            names = sorted(by_instance)
            stack = torch.from_numpy(np.stack([by_instance[n] for n in names]))
            n = len(names)
            if n == 1:
                self.shapes[category] = stack[0].numpy()
                continue
            # Pairwise Chamfer, then the instance with the lowest mean to the others. Chamfer is
            # symmetric (the same two terms summed in either order), so only the pairs i < j are
            # computed: half the work, the same matrix.
            first, second = torch.triu_indices(n, n, offset=1)
            pairwise = np.zeros((n, n), dtype=np.float32)
            upper = ops.chamfer_distance(stack[first], stack[second]).numpy()
            pairwise[first.numpy(), second.numpy()] = upper
            pairwise[second.numpy(), first.numpy()] = upper
            self.shapes[category] = stack[int(np.argmin(pairwise.sum(axis=1)))].numpy()
        return self

    def predict(self, record: Mapping[str, Any], num_points: int | None = None) -> dict:
        category = record["category"]
        if category not in self.rotations:
            raise UserError(f"category-mean baseline: category {category!r} not in training split")
        image_size = record.get("image_size")
        K_crop = np.asarray(record["K_crop"], dtype=np.float64)
        if image_size is None:
            image_size = (int(round(2 * K_crop[0, 2] + 1)), int(round(2 * K_crop[1, 2] + 1)))
        points = self.shapes.get(category)
        if points is None:
            points = np.zeros((num_points or 1, 3), np.float32)
        return {
            "pred_points": points,
            "R_pred": self.rotations[category],
            "t_pred": decode_crop_translation(self.crop_params[category], K_crop, image_size),
            "s_pred": float(math.exp(self.log_scales[category])),
        }


def category_mean_records(train_set, records: Sequence[Mapping[str, Any]]) -> list[dict]:
    """The category-mean baseline, fitted on up to 600 objects of ``train_set``, in place of
    the model in ``records`` (from `predict_dataset`, the first with its ``image``), scored by
    `object_metrics`."""
    mean = CategoryMeanBaseline().fit(train_set, max_samples=600)
    H, W = records[0]["image"].shape[-2:] if "image" in records[0] else (0, 0)
    mean_records = baseline_records(mean, records, (int(W), int(H)))
    object_metrics(mean_records)
    return mean_records


def baseline_records(baseline, records: Sequence[Mapping[str, Any]], image_size_wh) -> list[dict]:
    """Ground truth of ``records`` with the predictions of ``baseline`` (a fitted
    :class:`CategoryMeanBaseline`) in place of the model's."""
    out = []
    for record in records:
        # Ground truth only: nothing the model predicted, nor a metric computed from it.
        row = {k: v for k, v in record.items() if k not in MODEL_KEYS}
        row.update(baseline.predict({**record, "image_size": image_size_wh}))
        out.append(row)
    return out
