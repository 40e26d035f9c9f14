"""Evaluation: report tables, the category-mean baseline, results pickles and the full
``glissando evaluate`` run on a tiny generated dataset."""

from __future__ import annotations

import json
import math
import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from _synth_fixture import tiny_data_root, tiny_overrides
from glissando.evaluation.baseline import (
    CategoryMeanBaseline,
    chordal_mean,
    crop_translation_params,
    decode_crop_translation,
)
from glissando.evaluation.records import aggregate
from glissando.evaluation.report import category_table, format_value, markdown_table
from glissando.evaluation.results import image_results

tiny_data = pytest.fixture(scope="module")(tiny_data_root)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_markdown_table_and_cells():
    text = markdown_table(["method", "a", "b"], [["x", "1.00", "2"], ["longer name", "3", "4.5"]])
    lines = text.strip().splitlines()
    assert lines[0].startswith("| method") and lines[1].startswith("|:")
    assert len({len(line) for line in lines}) == 1  # aligned columns
    assert format_value(0.1234, "pct") == "12.34%" and format_value(float("nan")) == "-"
    assert format_value(None) == "-" and format_value(1.005, digits=1) == "1.0"
    with pytest.raises(ValueError, match="every row needs 3 cells"):
        markdown_table(["a", "b", "c"], [["1", "2"]])
    table = category_table(
        {"m": {"mug": {"app_0.2": 0.5, "app_0.5": 0.75}, "overall": {"app_0.2": 0.5}}},
        ["mug"],
        "app_0.2",
        "pct",
        second_metric="app_0.5",
    )
    assert "50.00%/75.00%" in table and "50.00%/-" in table


def test_aggregate_overall_is_the_mean_over_categories():
    records = [
        {"category": "mug", "chamfer_x1000": 1.0, "acc_10deg10cm": 1.0},
        {"category": "mug", "chamfer_x1000": 3.0, "acc_10deg10cm": 0.0},
        {"category": "can", "chamfer_x1000": 10.0, "acc_10deg10cm": 1.0},
    ]
    out = aggregate(records, ["mug", "can", "bowl"])
    assert out["mug"]["chamfer_x1000"] == 2.0 and out["mug"]["count"] == 2
    assert "bowl" not in out
    assert out["overall"]["chamfer_x1000"] == pytest.approx(6.0)  # (2 + 10) / 2
    assert out["all_objects"]["chamfer_x1000"] == pytest.approx(14.0 / 3)
    assert out["overall"]["acc_10deg10cm"] == pytest.approx(0.75)


def test_crop_translation_parameters_round_trip_and_are_crop_invariant():
    K = np.array([[120.0, 0.0, 31.5], [0.0, 118.0, 30.5], [0.0, 0.0, 1.0]])
    for t in (np.array([0.05, -0.02, 0.7]), np.array([-0.1, 0.08, 1.3])):
        params = crop_translation_params(t, K, (64, 62))
        np.testing.assert_allclose(decode_crop_translation(params, K, (64, 62)), t, atol=1e-12)
    # The centre of the crop at 1 m with a 0.5 m-wide crop: offsets 0, log width log(0.5).
    t = np.array([0.0, 0.0, 1.0])
    K_centre = np.array([[128.0, 0, 31.5], [0, 128.0, 31.5], [0, 0, 1.0]])
    np.testing.assert_allclose(
        crop_translation_params(t, K_centre, (64, 64)), [0.0, 0.0, math.log(0.5)], atol=1e-12
    )


def test_chordal_mean_of_rotations():
    R = _rotation(np.array([0.3, 1.0, -0.2]), 0.8)
    np.testing.assert_allclose(chordal_mean(np.stack([R, R, R])), R, atol=1e-12)
    # Symmetric spread about R: the mean is R.
    axis = np.array([1.0, 0.0, 0.0])
    spread = np.stack([R @ _rotation(axis, a) for a in (-0.3, 0.3)])
    np.testing.assert_allclose(chordal_mean(spread), R, atol=1e-12)


class _FakeDataset:
    """Samples with given clouds and poses (the baseline reads only these keys)."""

    def __init__(self, clouds, categories, R, t, s):
        self.items = []
        K = np.array([[100.0, 0, 15.5], [0, 100.0, 15.5], [0, 0, 1]], dtype=np.float32)
        for i, (cloud, category) in enumerate(zip(clouds, categories)):
            self.items.append(
                {
                    "image": np.zeros((3, 32, 32), np.float32),
                    "K_crop": K,
                    "points": cloud,
                    "R": R[i],
                    "t": t[i],
                    "s": s[i],
                    "category": category,
                    "instance_id": f"inst{i}",
                    "symmetric": False,
                }
            )

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_category_mean_baseline_picks_the_medoid_and_mean_pose():
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.3, 0.3, (64, 3)).astype(np.float32)
    # Three near-copies and one outlier: the medoid is one of the near-copies, not the outlier.
    clouds = [base + 0.01 * i for i in range(3)] + [base * 0.2]
    R = [_rotation(np.array([0, 1.0, 0]), a) for a in (0.1, 0.2, 0.3, 0.2)]
    t = [np.array([0.0, 0.0, z]) for z in (0.5, 0.6, 0.7, 0.6)]
    s = [0.1, 0.2, 0.4, 0.2]
    baseline = CategoryMeanBaseline().fit(_FakeDataset(clouds, ["mug"] * 4, R, t, s))
    assert np.allclose(baseline.shapes["mug"], clouds[1])  # the middle copy is the medoid
    np.testing.assert_allclose(baseline.rotations["mug"], R[1], atol=1e-3)
    assert math.exp(baseline.log_scales["mug"]) == pytest.approx((0.1 * 0.2 * 0.4 * 0.2) ** 0.25)
    record = {
        "category": "mug",
        "K_crop": np.array([[100.0, 0, 15.5], [0, 100.0, 15.5], [0, 0, 1]]),
        "image_size": (32, 32),
    }
    prediction = baseline.predict(record)
    # Every training centre was on the optical axis: so is the prediction, at the mean log depth.
    assert prediction["t_pred"][:2] == pytest.approx([0, 0], abs=1e-9)
    assert prediction["t_pred"][2] == pytest.approx((0.5 * 0.6 * 0.7 * 0.6) ** 0.25)


def test_image_results_follow_the_official_layout():
    R = np.eye(3)
    records = [
        {
            "image_id": "CAMERA/test/00000/0000",
            "category_id": 6,
            "s": 0.2,
            "R": R,
            "t": np.array([0, 0, 1.0]),
            "s_pred": 0.25,
            "R_pred": R,
            "t_pred": np.array([0, 0, 1.1]),
            "points": np.array([[-0.3, -0.2, -0.1], [0.3, 0.2, 0.1]]),
            "pred_points": np.zeros((2, 3)),
            "handle_visible": True,
            "crop_box": np.array([10.0, 20.0, 110.0, 120.0]),
        },
    ]
    (result,) = image_results(records)
    assert result["gt_RTs"].shape == (1, 4, 4) and result["gt_RTs"][0, 0, 0] == pytest.approx(0.2)
    assert result["pred_RTs"][0, 2, 3] == pytest.approx(1.1)
    np.testing.assert_allclose(result["gt_scales"][0], [0.6, 0.4, 0.2])
    np.testing.assert_allclose(result["gt_bboxes"][0], [20.0, 10.0, 120.0, 110.0])  # y1 x1 y2 x2
    (gt_scale,) = image_results(records, gt_scale=True)
    assert gt_scale["pred_RTs"][0, 0, 0] == pytest.approx(0.2)


def nocs_sample_names(root, split):
    from glissando.data.options import DatasetOptions
    from glissando.data.registry import build_dataset

    # Evaluation's objects: every visible one, without the training-only filters.
    options = DatasetOptions(training_filters=False)
    return build_dataset("nocs", root, split, options).sample_names()


@pytest.mark.slow
def test_evaluate_writes_every_file(tiny_data, tmp_path):
    from glissando.cli import main
    from glissando.train import fit, load_config

    config = load_config(
        CONFIGS / "demo.yaml", tiny_overrides(tiny_data, **{"trainer.max_epochs": 1})
    )
    fit(config, tmp_path / "run")
    out = tmp_path / "eval"
    code = main(
        [
            "evaluate",
            str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
            "--data",
            str(tiny_data),
            "--split",
            "camera_test",
            "--out",
            str(out),
            "--baseline",
            str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
            "--occlusion-images",
            "2",
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    methods = metrics["methods"]
    assert "Glissando-Net" in methods and "category mean (medoid shape, mean pose)" in methods
    assert any(name.startswith("baseline:") for name in methods)
    overall = methods["Glissando-Net"]["overall"]
    for key in (
        "chamfer_x1000",
        "app_0.2",
        "app_0.5",
        "app_0.2_gt_scale",
        "acc_10deg10cm",
        "rot_err_deg",
        "trans_err_cm",
        "rot_err_median_deg",
        "rot_under_30deg",
        "trans_err_diag",
        "acc_10deg_0.2d",
    ):
        assert key in overall and np.isfinite(overall[key]), key
    # Generated data: the size and depth bound of masked crops is reported beside the errors.
    bound = metrics["size_depth_bound"]["overall"]
    assert 0 < bound["scale_err_pct"] < 20 and np.isfinite(bound["trans_err_cm"])
    assert "bound: best predictor that cannot see the size" in (out / "report.md").read_text()
    # The same checkpoint given as --baseline gives the same numbers.
    baseline = next(v for k, v in methods.items() if k.startswith("baseline:"))
    assert baseline["overall"]["chamfer_x1000"] == pytest.approx(overall["chamfer_x1000"])
    assert set(metrics["occlusion"]) == {
        "none",
        "top",
        "bottom",
        "left",
        "right",
        "centre",
        "average over occlusions",
    }
    # The occlusion protocol samples images (every object of 2 of the split's images), lists
    # them, and reports the paper's values beside ours.
    listed = json.loads((out / "occlusion_images.json").read_text())
    images = {e["image"] for e in listed["samples"]}
    assert len(images) == 2 and metrics["occlusion_protocol"]["images_drawn"] == 2
    test_objects = Counter(r["image"] for r in nocs_sample_names(tiny_data, "camera_test"))
    assert metrics["occlusion_protocol"]["objects"] == sum(test_objects[i] for i in images)
    assert metrics["occlusion"]["none"]["count"] == metrics["occlusion_protocol"]["objects"]
    assert "Chamfer x1000 (paper)" in (out / "report.md").read_text()
    assert metrics["nocs_map"]["Glissando-Net"]["legacy"]["mAP"]
    report = (out / "report.md").read_text()
    for needle in (
        "Chamfer x1000",
        "10deg10cm",
        "APP",
        "GT scale",
        "Occlusion study",
        "NOCS mAP",
        "figures/qualitative.png",
        "figures/overlays.png",
        "figures/curves.png",
    ):
        assert needle in report, needle
    for name in ("qualitative.png", "overlays.png", "curves.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    # report.html: the same tables, the figures inlined, the samples in 3-D, the error plots.
    page = (out / "report.html").read_text()
    assert "<table>" in page and "Occlusion study" in page and 'src="figures/' not in page
    assert "glissando-sample-0" in page and "glissando-errors" in page
    pickles = sorted((out / "results").glob("results_camera_test_*.pkl"))
    assert pickles
    with open(pickles[0], "rb") as handle:
        result = pickle.load(handle)
    assert {
        "gt_class_ids",
        "gt_RTs",
        "gt_scales",
        "pred_class_ids",
        "pred_RTs",
        "pred_scales",
        "pred_scores",
        "image_path",
    } <= set(result)
    assert (
        sum(len(pickle.load(open(p, "rb"))["gt_class_ids"]) for p in pickles)
        == (metrics["summary"]["objects"])
    )
    # Without --split: the checkpoint's validation split; without --train-split: the baseline
    # is fitted on the checkpoint's training splits.
    checkpoint = str(tmp_path / "run" / "checkpoints" / "last.ckpt")
    quick = ["--no-occlusion", "--no-figures", "--max-samples", "4"]
    base = ["evaluate", checkpoint, "--data", str(tiny_data), "--out", str(out), *quick]
    # --out holds the evaluation above: refused unless --overwrite, which replaces it whole.
    assert main(base + ["--train-split", "none"]) == 2
    assert (out / "figures").is_dir()
    base.append("--overwrite")
    assert main(base + ["--train-split", "none"]) == 0
    assert not (out / "figures").exists()  # nothing of the earlier run is left beside the new
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(".")) == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["summary"]["split"] == "camera_val"
    assert "category mean (medoid shape, mean pose)" not in metrics["methods"]
    assert main(base + ["--split", "camera_test"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "category mean (medoid shape, mean pose)" in metrics["methods"]
    # A split the dataset does not have is an error listing the valid ones; nothing is written.
    for flag in ("--split", "--train-split"):
        bad = tmp_path / f"bad{flag}"
        args = [
            "evaluate",
            checkpoint,
            "--data",
            str(tiny_data),
            "--out",
            str(bad),
            flag,
            "s1_test",
        ]
        assert main(args + quick) == 2 and not bad.exists()


def test_evaluate_rejects_bad_arguments(tmp_path):
    from glissando.cli import main

    assert (
        main(
            [
                "evaluate",
                str(tmp_path / "missing.ckpt"),
                "--data",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert (
        main(
            [
                "evaluate",
                "x.ckpt",
                "--data",
                str(tmp_path / "nowhere"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )


def test_model_variant_names_the_switches_that_differ_from_the_paper():
    from glissando.evaluation.report import model_variant
    from glissando.model import GlissandoConfig

    paper = GlissandoConfig.paper()
    assert model_variant(paper) == "Glissando-Net as in the paper, unmasked crops"
    text = model_variant(
        paper.replace(
            point_encoder=False,
            input_masked=True,
            num_categories=6,
            category_to_decoder=True,
            category_templates=True,
            image_norm="batch",
        )
    )
    assert "templates" not in model_variant(paper.replace(num_categories=6))
    for words in (
        "Glissando-Net*",
        "category head feeding the point decoder",
        "per-category point templates",
        "batch norm",
    ):
        assert words in text
    assert "masked input crops" in text and "unmasked" not in text


def test_evaluate_exits_2_when_samples_were_skipped(tmp_path, capsys, monkeypatch):
    """The report of what could be read is kept, and the exit code says some samples were not
    (the skip-count-report rule for long jobs)."""
    import glissando.evaluation.run as evaluate_module
    from glissando.cli import main

    def fake_evaluate(checkpoint, data, split, out_dir, **kwargs):
        (Path(out_dir) / "metrics.json").write_text("{}")
        return {"summary": {"skipped": 3, "objects": 17}}

    monkeypatch.setattr(evaluate_module, "evaluate", fake_evaluate)
    (tmp_path / "data").mkdir()
    out = tmp_path / "eval"
    argv = ["evaluate", "x.ckpt", "--data", str(tmp_path / "data"), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "3 sample(s) could not be read and were skipped" in err and "the 17 evaluated" in err
    assert (out / "metrics.json").is_file()  # the report of the rest is there


@pytest.mark.parametrize("count", [2, 5, 9])
def test_the_medoid_is_that_of_the_full_pairwise_matrix(count):
    from glissando.ops import chamfer_distance_naive

    rng = np.random.default_rng(count)
    clouds = [
        (rng.normal(0, 0.1, (40, 3)) * rng.uniform(0.5, 1.5, 3)).astype(np.float32)
        for _ in range(count)
    ]
    R = [np.eye(3)] * count
    t = [np.array([0.0, 0.0, 0.6])] * count
    baseline = CategoryMeanBaseline().fit(
        _FakeDataset(clouds, ["can"] * count, R, t, [0.2] * count)
    )
    stack = torch.from_numpy(np.stack(clouds))
    full = torch.stack(
        [
            torch.stack(
                [
                    chamfer_distance_naive(stack[i : i + 1], stack[j : j + 1])[0]
                    for j in range(count)
                ]
            )
            for i in range(count)
        ]
    )
    expected = clouds[int(full.sum(dim=1).argmin())]
    np.testing.assert_array_equal(baseline.shapes["can"], expected)
