"""Diagnostic: where a checkpoint's Chamfer comes from, split by the category head's verdict.

Usage: python tools/error_breakdown.py CHECKPOINT DATA_ROOT [SPLIT]   (SPLIT: camera_test)

For a model with the auxiliary category head (``model.num_categories``), runs it over SPLIT (as
``glissando evaluate`` does: z = 0, no augmentation) and prints, per true category: the objects,
the head's accuracy, the mean Chamfer x1000 over all objects / those the head got right / those it
got wrong, the category-mean baseline's Chamfer x1000 on the same objects (the medoid training
shape of the true category, `glissando.evaluation.baseline.category_mean_records`), and the
confusion row (predicted categories). Means over the categories close the table, as in the report.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np

from glissando.categories import NOCS_CATEGORIES
from glissando.evaluation.baseline import category_mean_records
from glissando.evaluation.inference import predict_dataset
from glissando.evaluation.records import object_metrics
from glissando.evaluation.run import evaluation_data_config
from glissando.train.data import build_dataset
from glissando.weights import load_training_checkpoint


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def main() -> None:
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    checkpoint, root = sys.argv[1], sys.argv[2]
    split = sys.argv[3] if len(sys.argv) == 4 else "camera_test"
    model, hparams = load_training_checkpoint(checkpoint)
    if model.category_head is None:
        raise SystemExit(f"{checkpoint}: the model has no category head (model.num_categories)")
    data_cfg = evaluation_data_config(hparams, root)
    dataset = build_dataset(data_cfg, split, model.config, training=False)
    records, _ = predict_dataset(model, dataset, keep_images=1)
    object_metrics(records)
    train_set = build_dataset(data_cfg, "camera_train", model.config, training=False)
    base = category_mean_records(train_set, records)

    header = "category  n  head acc  Chamfer all / right / wrong  baseline  predicted as"
    print(f"{checkpoint} on {split} ({len(records)} objects)\n{header}")
    rows = []
    for category in sorted({r["category"] for r in records}, key=NOCS_CATEGORIES.index):
        mine = [i for i, r in enumerate(records) if r["category"] == category]
        right = [i for i in mine if records[i]["category_acc"] == 1.0]
        wrong = [i for i in mine if records[i]["category_acc"] == 0.0]
        chamfer = [records[i]["chamfer_x1000"] for i in mine]
        row = (
            len(right) / len(mine),
            _mean(chamfer),
            _mean([records[i]["chamfer_x1000"] for i in right]),
            _mean([records[i]["chamfer_x1000"] for i in wrong]),
            _mean([base[i]["chamfer_x1000"] for i in mine]),
        )
        rows.append(row)
        confusion = Counter(NOCS_CATEGORIES[int(records[i]["category_pred_id"]) - 1] for i in wrong)
        print(
            f"{category:8s} {len(mine):3d}  {row[0]:7.1%}  {row[1]:6.2f} / {row[2]:5.2f} / "
            f"{row[3]:5.2f}  {row[4]:8.2f}  {dict(confusion)}"
        )
    acc, allc, rightc, wrongc, basec = np.nanmean(np.array(rows), axis=0)
    means = f"{allc:6.2f} / {rightc:5.2f} / {wrongc:5.2f}  {basec:8.2f}"
    print(f"{'mean':8s} {'':3s}  {acc:7.1%}  {means}")


if __name__ == "__main__":
    main()
