"""The Pix3D shape protocol of the paper's Table 4 (docs/formats.md, "Pix3D"; docs/evaluation.md).

Per object, the Total3D-comparable Chamfer of :func:`glissando.metrics.pix3d_chamfer`: each cloud
on its own in the canonical frame, centred on its bounding-box centre and scaled so that its
longest box side is 2, then squared nearest-neighbour distances, mean per direction, the two
directions summed, x1000 (the paper's "units of 1e-3"). The protocol samples 10,000 points per
surface (area-weighted); the ground-truth cloud has ``data.num_points`` points and the predicted
one the model's ``num_points`` (both 10,000 in ``configs/pix3d*.yaml``).

Per method, the table has the mean over the objects of each category in the paper's column order
(:data:`TABLE4_CATEGORIES`), the mean over the nine categories and the mean over the seven
without tool and wardrobe (the paper's category-level comparison leaves those two out), both means
over categories (the paper's convention, stated in its rebuttal note). The paper's own rows
(:data:`PAPER_TABLE4`, transcribed from its Table 4) are shown beside ours for the split's
protocol: S1 (instance level: a model may be in train and test) or S2 (category level: train and
test models disjoint).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: The per-object metric name in evaluation records and ``metrics.json``.
METRIC = "pix3d_chamfer_x1000"
#: Table 4's column order (not the split files' id order of ``PIX3D_CATEGORIES``).
TABLE4_CATEGORIES = (
    "bed",
    "bookcase",
    "chair",
    "desk",
    "sofa",
    "table",
    "tool",
    "wardrobe",
    "misc",
)
#: The categories left out of the paper's category-level (S2) mean.
LEFT_OUT_OF_MEAN_7 = ("tool", "wardrobe")
#: The points per surface the protocol samples.
PROTOCOL_POINTS = 10_000
#: Evaluation split -> Table 4 protocol.
SPLIT_PROTOCOL = {"s1_test": "S1", "s1_train": "S1", "s2_test": "S2", "s2_train": "S2"}
#: What each protocol is, in words.
PROTOCOL_NAMES = {
    "S1": "instance level (Mesh R-CNN split S1: images split at random, models shared)",
    "S2": "category level (Mesh R-CNN split S2: train and test models disjoint)",
}

#: The paper's Table 4 (Chamfer x1000 under this protocol), per protocol and method: the values
#: of the nine categories (None where the paper has "-") and the "mean" column as printed (the
#: mean over nine categories for the S1 rows, over seven for the S2 rows, per the rebuttal note).
PAPER_TABLE4: dict[str, dict[str, dict[str, Any]]] = {
    "S1": {
        "AtlasNet (paper, via Total3D)": {
            "values": (9.03, 6.91, 8.37, 8.59, 6.24, 19.46, 6.95, 4.78, 40.05),
            "printed_mean": 12.26,
        },
        "TMN (paper, via Total3D)": {
            "values": (7.78, 5.93, 6.86, 7.08, 4.25, 17.42, 4.13, 4.09, 23.68),
            "printed_mean": 9.03,
        },
        "Total3D (paper)": {
            "values": (5.99, 6.56, 5.32, 5.93, 3.36, 14.19, 3.12, 3.83, 26.93),
            "printed_mean": 8.36,
        },
        "Glissando-Net (paper)": {
            "values": (2.61, 4.85, 2.21, 4.00, 1.28, 3.75, 13.39, 1.82, 11.68),
            "printed_mean": 5.06,
        },
    },
    "S2": {
        "Mesh R-CNN (paper)": {
            "values": (15.48, 14.14, 9.90, 20.70, 5.30, 26.54, None, None, 31.08),
            "printed_mean": 17.59,
        },
        "Glissando-Net (paper)": {
            "values": (5.98, 14.22, 6.65, 15.51, 1.69, 13.99, 40.96, 5.78, 24.78),
            "printed_mean": 11.83,
        },
    },
}


def protocol_of(dataset: str, split: str) -> str | None:
    """``"S1"`` / ``"S2"`` for a Pix3D split of the Mesh R-CNN files, None otherwise (Pix3D's
    ``all`` has no Table 4 protocol but is still scored with the Chamfer protocol)."""
    if dataset != "pix3d":
        return None
    return SPLIT_PROTOCOL.get(split)


def add_protocol_chamfer(records: Sequence[dict[str, Any]]) -> None:
    """Add :data:`METRIC` (:func:`glissando.metrics.pix3d_chamfer` of ``pred_points`` against
    the ground-truth ``points``) to every record that has both (in place)."""
    from glissando.metrics import pix3d_chamfer

    for record in records:
        if "points" in record and "pred_points" in record:
            record[METRIC] = float(pix3d_chamfer(record["pred_points"], record["points"]))


def _means(values: Mapping[str, float | None]) -> dict[str, Any]:
    """Mean over the nine categories and over the seven without tool and wardrobe, each over
    the categories that have a value, with the number of categories it averages."""
    nine = [values[c] for c in TABLE4_CATEGORIES if values.get(c) is not None]
    seven = [
        values[c]
        for c in TABLE4_CATEGORIES
        if c not in LEFT_OUT_OF_MEAN_7 and values.get(c) is not None
    ]
    return {
        "mean_9": float(np.mean(nine)) if nine else None,
        "mean_9_categories": len(nine),
        "mean_7": float(np.mean(seven)) if seven else None,
        "mean_7_categories": len(seven),
    }


def table4_row(per_category: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """One method's Table 4 row from its ``records.aggregate`` result: ``{category: mean or
    None, ..., "mean_9", "mean_7", "mean_9_categories", "mean_7_categories"}``."""
    values = {c: per_category.get(c, {}).get(METRIC) for c in TABLE4_CATEGORIES}
    return {**values, **_means(values)}


def paper_rows(protocol: str | None) -> dict[str, dict[str, Any]]:
    """The paper's rows of ``protocol`` in :func:`table4_row`'s layout (means computed from the
    transcribed values) plus ``printed_mean``; empty for None."""
    rows = {}
    for name, entry in PAPER_TABLE4.get(protocol or "", {}).items():
        values = dict(zip(TABLE4_CATEGORIES, entry["values"]))
        rows[name] = {**values, **_means(values), "printed_mean": entry["printed_mean"]}
    return rows


def table4(
    methods: Mapping[str, Mapping[str, Mapping[str, float]]],
    split: str,
    *,
    train_splits: Sequence[str] = (),
    predicted_points: int | None = None,
    ground_truth_points: int | None = None,
) -> dict[str, Any]:
    """The Table 4 section of ``metrics.json``: ``{"protocol", "protocol_name", "split",
    "train_splits", "categories", "ours": {method: row}, "paper": {method: row},
    "points": {"predicted", "ground_truth", "protocol"}}``."""
    protocol = SPLIT_PROTOCOL.get(split)
    return {
        "protocol": protocol,
        "protocol_name": PROTOCOL_NAMES.get(protocol or "", "no Table 4 protocol for this split"),
        "split": split,
        "train_splits": list(train_splits),
        "categories": list(TABLE4_CATEGORIES),
        "ours": {name: table4_row(per_category) for name, per_category in methods.items()},
        "paper": paper_rows(protocol),
        "points": {
            "predicted": predicted_points,
            "ground_truth": ground_truth_points,
            "protocol": PROTOCOL_POINTS,
        },
    }
