"""Pix3D evaluation as the paper's Table 4: the Total3D-comparable Chamfer protocol, the table
(paper column order, means over 9 and 7 categories, the paper's rows) and `glissando evaluate` on
S1 and S2 of a fixture with split files and a known bad sample."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _tiny_model import write_untrained_checkpoint
from glissando.categories import PIX3D_CATEGORIES
from glissando.data.fixtures import write_pix3d_fixture
from glissando.evaluation import pix3d as pix3d_eval
from glissando.evaluation.records import aggregate
from glissando.evaluation.report import pix3d_table

REPO = Path(__file__).resolve().parents[1]
CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


def test_protocol_chamfer_of_a_hand_computed_case():
    # Prediction: the cube's corners and its centre, scaled by 5 and shifted. The protocol
    # normalises it back to the corners of [-1, 1]^3 plus the origin (box centre at the origin,
    # longest side 2). Prediction -> truth: eight zero distances and the centre at squared
    # distance 3, mean 3 / 9; truth -> prediction: every corner has its twin, mean 0. So
    # CD = 1000 * (1/3 + 0).
    pred = np.vstack([CUBE, [[0.0, 0.0, 0.0]]]) * 5.0 + [3.0, -1.0, 2.0]
    gt = CUBE * 0.25  # a different size: normalised on its own
    records = [{"pred_points": pred, "points": gt}, {"pred_points": gt, "points": gt}]
    pix3d_eval.add_protocol_chamfer(records)
    assert records[0][pix3d_eval.METRIC] == pytest.approx(1000.0 / 3.0, rel=1e-12)
    assert records[1][pix3d_eval.METRIC] == pytest.approx(0.0, abs=1e-12)
    # Not scale-invariant per axis: a box of sides (2, 1, 1) against the cube. Normalised, the
    # box stays (longest side 2); each of its corners (+-1, +-0.5, +-0.5) is 0.5^2 + 0.5^2 = 0.5
    # from the nearest cube corner, both ways: CD = 1000 * (0.5 + 0.5).
    box = CUBE * [1.0, 0.5, 0.5]
    records = [{"pred_points": box * 7.0, "points": CUBE}]
    pix3d_eval.add_protocol_chamfer(records)
    assert records[0][pix3d_eval.METRIC] == pytest.approx(1000.0, rel=1e-12)


def test_paper_rows_are_transcribed_consistently_with_the_printed_means():
    # The printed "mean" is over nine categories for S1 and over seven for S2 (rebuttal note):
    # recomputing it from the transcribed values catches a mistyped cell.
    for name, row in pix3d_eval.paper_rows("S1").items():
        assert row["mean_9"] == pytest.approx(row["printed_mean"], abs=0.006), name
    for name, row in pix3d_eval.paper_rows("S2").items():
        assert row["mean_7"] == pytest.approx(row["printed_mean"], abs=0.006), name
    assert pix3d_eval.paper_rows("S2")["Glissando-Net (paper)"]["mean_9"] == pytest.approx(
        14.39, abs=0.006
    )
    assert set(pix3d_eval.TABLE4_CATEGORIES) == set(PIX3D_CATEGORIES)
    assert pix3d_eval.paper_rows(None) == {}


def test_table4_means_over_nine_and_seven_categories_in_the_papers_order():
    metric = pix3d_eval.METRIC
    records = []
    for number, category in enumerate(pix3d_eval.TABLE4_CATEGORIES):
        # Two objects per category, means 1, 2, ..., 9 in the table's order.
        records += [
            {"category": category, metric: number + 0.5},
            {"category": category, metric: number + 1.5},
        ]
    methods = {"ours": aggregate(records, list(PIX3D_CATEGORIES))}
    table = pix3d_eval.table4(methods, "s1_test", train_splits=["s1_train"])
    row = table["ours"]["ours"]
    assert [row[c] for c in pix3d_eval.TABLE4_CATEGORIES] == pytest.approx(list(range(1, 10)))
    assert row["mean_9"] == pytest.approx(5.0)
    # Without tool (7) and wardrobe (8): (1 + 2 + 3 + 4 + 5 + 6 + 9) / 7.
    assert row["mean_7"] == pytest.approx(30.0 / 7.0)
    assert table["protocol"] == "S1" and "Total3D (paper)" in table["paper"]
    text = pix3d_table(table)
    header = text.splitlines()[0]
    positions = [header.index(f" {c} ") for c in pix3d_eval.TABLE4_CATEGORIES]
    assert positions == sorted(positions)  # bed ... misc, the paper's order
    assert "| Glissando-Net (paper)" in text and "5.07" in text and "4.34" in text
    # A split lacking categories: the means say how many categories they cover.
    partial = pix3d_eval.table4({"ours": aggregate(records[:4], list(PIX3D_CATEGORIES))}, "s2_test")
    assert partial["ours"]["ours"]["mean_9_categories"] == 2
    assert "1.50 (2)" in pix3d_table(partial) and "Mesh R-CNN (paper)" in partial["paper"]


def _checkpoint(config_name: str, root: Path, path: Path) -> Path:
    """A training checkpoint of a randomly initialised tiny model with ``configs/<name>``'s
    resolved training config (what `glissando evaluate` reads: data settings and splits)."""
    from glissando.train.config import load_config

    config = load_config(
        REPO / "configs" / config_name,
        [
            f"data.root={root}",
            "data.num_workers=0",
            "data.num_points=300",
            "model.preset=tiny",
            "model.image_size=[32,64]",
        ],
    )
    return write_untrained_checkpoint(path, config, PIX3D_CATEGORIES)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("config_name", "protocol", "test_split", "train_split"),
    [("pix3d.yaml", "S1", "s1_test", "s1_train"), ("pix3d_s2.yaml", "S2", "s2_test", "s2_train")],
)
def test_evaluate_reports_table4_on_s1_and_s2(
    tmp_path, config_name, protocol, test_split, train_split
):
    from glissando.cli import main
    from glissando.evaluation.inference import predict_dataset
    from glissando.evaluation.run import evaluation_data_config
    from glissando.metrics import pix3d_chamfer
    from glissando.train.data import build_dataset
    from glissando.weights import load_training_checkpoint

    root = tmp_path / "pix3d"
    splits = write_pix3d_fixture(root, seed=3, known_bad=True)
    checkpoint = _checkpoint(config_name, root, tmp_path / "model.ckpt")
    out = tmp_path / "eval"
    args = ["evaluate", str(checkpoint), "--data", str(root), "--out", str(out)]
    assert main([*args, "--no-occlusion", "--no-figures"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    # The checkpoint's own split (the config's val_split), without its known bad sample,
    # which is skipped and counted.
    summary = metrics["summary"]
    assert summary["split"] == test_split
    assert summary["objects"] == len(splits[test_split])
    assert summary["dropped"] == {"known bad sample (mask does not match)": 1}
    table = metrics["pix3d_table4"]
    assert table["protocol"] == protocol and table["train_splits"] == [train_split]
    assert set(table["paper"]) == set(pix3d_eval.PAPER_TABLE4[protocol])
    assert table["points"] == {"predicted": 64, "ground_truth": 300, "protocol": 10_000}
    ours = table["ours"]["Glissando-Net"]
    # The table's cells are the per-category means of the protocol Chamfer of each object.
    model, hparams = load_training_checkpoint(checkpoint)
    dataset = build_dataset(
        evaluation_data_config(hparams, root), test_split, model.config, training=False
    )
    records, _ = predict_dataset(model, dataset)
    for category in ("chair", "table"):
        values = [
            pix3d_chamfer(r["pred_points"], r["points"])
            for r in records
            if r["category"] == category
        ]
        assert ours[category] == pytest.approx(np.mean(values), rel=1e-6)
    assert ours["bed"] is None and ours["mean_9_categories"] == 2
    assert ours["mean_9"] == pytest.approx((ours["chair"] + ours["table"]) / 2)
    # The category-mean baseline (fitted on the training split) is a row of the table too.
    assert "category mean (medoid shape, mean pose)" in table["ours"]
    report = (out / "report.md").read_text()
    assert f"## Pix3D shape, {protocol} (paper Table 4 layout)" in report
    assert "1 known bad sample (mask does not match)" in report
    assert f"fitted on {train_split} only" in report
