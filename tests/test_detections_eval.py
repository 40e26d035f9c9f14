"""REAL275 on detections (the peers' protocol): detection files in both formats, predictions from
the detected masks with the detector's classes and scores, and a mAP equal to `glissando
nocs-eval` on the written results pickles. The fixture has a false positive, a missed object and
a wrong class."""

from __future__ import annotations

import json
import pickle
import types
from pathlib import Path

import numpy as np
import pytest

from _tiny_model import write_untrained_checkpoint
from glissando.categories import NOCS_CATEGORIES
from glissando.data.fixtures import box_vertices, write_nocs_fixture
from glissando.data.io import read_mask
from glissando.data.nocs_layout import REAL_K
from glissando.errors import UserError
from glissando.evaluation.detections import detection_results, open_folder, read_mrcnn_pickle
from glissando.evaluation.results import nocs_map_metrics, write_results_pickles
from glissando.predict_io import rle_encode

REPO = Path(__file__).resolve().parents[1]
BOTTLE, CAN = NOCS_CATEGORIES.index("bottle") + 1, NOCS_CATEGORIES.index("can") + 1


@pytest.fixture(scope="module")
def real_test(tmp_path_factory):
    return write_real_test(tmp_path_factory.mktemp("real275") / "data")


def write_real_test(root: Path):
    """A REAL275-layout test split of two images with two bottles each (gts pickles included)
    and SPD-style Mask R-CNN results in ROOT/mrcnn_results/real_test:

    - image 0000: bottle 1 detected as a bottle (score 0.9), bottle 2 detected as a can (0.8:
      a wrong class), and a false-positive bottle on the background (0.95);
    - image 0001: bottle 1 detected (0.7), bottle 2 missed.
    """
    truth = write_nocs_fixture(
        root, "real", "test", n_images=2, objects_per_image=2, seed=21, categories=("bottle",)
    )
    (root / "gts/real_test").mkdir(parents=True)
    masks = {}
    for image in sorted({t["image"] for t in truth}):
        rows = sorted((t for t in truth if t["image"] == image), key=lambda t: t["instance_id"])
        rts = np.stack([np.block([[t["s"] * t["R"], t["t"][:, None]], [0, 0, 0, 1]]) for t in rows])
        scene, name = image.split("/")[-2:]
        with open(root / f"gts/real_test/results_real_test_{scene}_{name}.pkl", "wb") as handle:
            pickle.dump({"gt_RTs": rts, "image_path": image}, handle)
        masks[image] = read_mask(root / f"{image}_mask.png")
    first, second = sorted(masks)
    background = np.zeros(masks[first].shape, bool)
    background[10:60, 10:80] = True
    assert not (background & (masks[first] != 255)).any()
    detections = {
        first: [
            (masks[first] == 1, BOTTLE, 0.9),
            (masks[first] == 2, CAN, 0.8),
            (background, BOTTLE, 0.95),
        ],
        second: [(masks[second] == 1, BOTTLE, 0.7)],
    }
    folder = root / "mrcnn_results/real_test"
    folder.mkdir(parents=True)
    for image, rows in detections.items():
        scene, name = image.split("/")[-2:]
        stack = np.stack([m for m, _, _ in rows], axis=-1)
        rois = []
        for m, _, _ in rows:
            ys, xs = np.nonzero(m)
            rois.append([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1])
        with open(folder / f"results_test_{scene}_{name}.pkl", "wb") as handle:
            pickle.dump(
                {
                    "class_ids": np.array([c for _, c, _ in rows], np.int32),
                    "rois": np.array(rois, np.int32),
                    "scores": np.array([s for _, _, s in rows], np.float32),
                    "masks": stack,
                },
                handle,
            )
    return root, truth, masks, detections


def write_real_test_with_a_wide_box(root: Path):
    """:func:`write_real_test`, then in image 0000 bottle 1's mask gets a one-pixel stripe 625 px
    wide (a box wider than the 600 px of Object-DeformNet's training filter; its pose stays the
    gts pickle's), its detection is that mask, a fourth detection has an empty mask, and the
    folder holds a file for an image the split does not have. The detection files hold
    3 + 1 + 1 + 1 = 6 detections: 5 can be predicted."""
    from PIL import Image

    root, truth, masks, detections = write_real_test(root)
    first = sorted(masks)[0]
    mask_path = root / f"{first}_mask.png"
    mask = np.array(Image.open(mask_path))
    assert (mask[470] == 255).all()  # a background row
    mask[470, 5:630] = 1
    Image.fromarray(mask).save(mask_path)
    masks[first] = mask
    empty = np.zeros(mask.shape, bool)
    detections[first] = [(mask == 1, BOTTLE, 0.9), *detections[first][1:], (empty, BOTTLE, 0.5)]
    folder = root / "mrcnn_results/real_test"
    scene, name = first.split("/")[-2:]
    for stem, rows in (
        (f"{scene}_{name}", detections[first]),
        ("scene_9_0000", [(mask == 1, 1, 1.0)]),
    ):
        with open(folder / f"results_test_{stem}.pkl", "wb") as handle:
            pickle.dump(
                {
                    "class_ids": np.array([c for _, c, _ in rows], np.int32),
                    "rois": np.zeros((len(rows), 4), np.int32),  # unused: crops come from masks
                    "scores": np.array([s for _, _, s in rows], np.float32),
                    "masks": np.stack([m for m, _, _ in rows], axis=-1),
                },
                handle,
            )
    return root, truth, masks, detections


@pytest.fixture(scope="module")
def real_test_wide(tmp_path_factory):
    return write_real_test_with_a_wide_box(tmp_path_factory.mktemp("real275_wide") / "data")


def _nocs_training_config(root: Path):
    from glissando.train.config import load_config

    return load_config(
        REPO / "configs" / "nocs.yaml",
        [
            f"data.root={root}",
            "data.num_workers=0",
            "data.num_points=128",
            "data.val_split=real_test",
            "model.preset=tiny",
        ],
    )


def test_evaluation_keeps_the_images_the_training_filter_drops(real_test_wide):
    from glissando.evaluation.run import evaluated_objects, evaluation_data_config
    from glissando.train.config import model_config_from
    from glissando.train.data import build_dataset

    root, truth, _, _ = real_test_wide
    config = _nocs_training_config(root)
    model_config = model_config_from(config["model"])
    data_cfg = evaluation_data_config({"train": config}, root)
    # Training (and its validation) drops the whole image with the wide box ...
    trained_on = build_dataset(data_cfg, "real_test", model_config, training=False)
    reason = "image with a box wider than 600 or taller than 440 px"
    assert trained_on.summary()["dropped"] == {reason: 2}
    assert len(trained_on) == 2
    # ... evaluation scores every visible object, as the official evaluation does.
    evaluated = evaluated_objects(
        data_cfg,
        "real_test",
        model_config,
        occlusion_on="crop",
        max_samples=None,
        whole_images=True,
    )
    assert len(evaluated) == len(truth) == 4
    assert evaluated.summary()["dropped"] == {}
    wide = next(
        r for r in evaluated.records if r["instance_id"] == 1 and r["image"].endswith("0000")
    )
    assert wide["box"][2] - wide["box"][0] > 600
    sample = evaluated[evaluated.records.index(wide)]  # still cropped and resized
    assert tuple(sample["image"].shape[1:]) == tuple(model_config.image_size)


class _OraclePredictor:
    """Returns the true pose and box of the instance a detected mask covers most, and a pose far
    from every object for a mask on the background (the Predictor's interface)."""

    categories = list(NOCS_CATEGORIES)
    config = None

    def __init__(self, truth, masks):
        self.truth, self.masks, self.image = truth, masks, None

    def predict(self, pixels, K, masks, categories, scores):
        out = []
        for mask in masks:
            ids, counts = np.unique(self.masks[self.image][mask], return_counts=True)
            inst = int(ids[np.argmax(counts)])
            row = next(
                (t for t in self.truth if t["image"] == self.image and t["instance_id"] == inst),
                None,
            )
            if row is None:  # background: a box 5 m away
                R, t, s, extents = np.eye(3), np.array([5.0, 5.0, 5.0]), 0.2, np.ones(3) / 3**0.5
            else:
                R, t, s, extents = row["R"], row["t"], row["s"], row["extents"]
            out.append(
                types.SimpleNamespace(
                    R=R, t=t, s=s, points_canonical=box_vertices(extents), crop_box=np.zeros(4)
                )
            )
        return out


def _truth_records(truth):
    return [
        {
            "image_id": t["image"],
            "category_id": t["class_id"],
            "s": t["s"],
            "R": t["R"],
            "t": t["t"],
            "points": box_vertices(t["extents"]),
            "handle_visible": True,
            "crop_box": np.array([0.0, 0.0, 10.0, 10.0]),
        }
        for t in truth
    ]


def _oracle_results(root, truth, masks, folder):
    oracle = _OraclePredictor(truth, masks)
    images = {t["image"]: (root / f"{t['image']}_color.png", REAL_K) for t in truth}

    class _Tracking(dict):  # tell the oracle which image it is predicting
        def __getitem__(self, key):
            oracle.image = key
            return dict.__getitem__(self, key)

    return detection_results(oracle, _truth_records(truth), _Tracking(images), open_folder(folder))


def test_false_positive_miss_and_wrong_class_count_as_in_the_official_matching(real_test, tmp_path):
    from glissando.cli import main

    root, truth, masks, _ = real_test
    results, counts = _oracle_results(root, truth, masks, root / "mrcnn_results/real_test")
    assert counts["images"] == 2 and counts["detections"] == 4 and counts["predicted"] == 4
    assert counts["left_out"] == {} and counts["bad_files"] == []
    by_image = {r["image_id"]: r for r in results}
    first, second = sorted(by_image)
    assert by_image[first]["pred_class_ids"].tolist() == [BOTTLE, CAN, BOTTLE]
    assert by_image[first]["pred_scores"].tolist() == pytest.approx([0.9, 0.8, 0.95])
    assert by_image[second]["gt_class_ids"].tolist() == [BOTTLE, BOTTLE]
    assert len(by_image[second]["pred_class_ids"]) == 1
    # By hand, bottles (4 in the ground truth): by score the false positive (0.95), then two
    # exact boxes (0.9, 0.7); the bottle detected as a can and the missed bottle are never
    # matched. Precision 0, 1/2, 2/3 at recall 0, 1/4, 1/2: AP = 1/4 * 2/3 + 1/4 * 2/3 = 1/3.
    # The can class has no ground truth: its false positive is left out of the mean.
    exact = nocs_map_metrics(results)["exact"]
    for name in ("IoU25", "IoU50", "IoU75"):
        assert exact["per_class"]["bottle"][name] == pytest.approx(1 / 3)
        assert exact["mAP"][name] == pytest.approx(1 / 3)
    assert exact["num_pred"]["can"] == 1 and exact["num_gt"]["can"] == 0
    # Pose AP counts only the pairs matched at IoU 0.1 (official): the two exact poses, AP 1.
    assert exact["mAP"]["5deg2cm"] == pytest.approx(1.0)
    # `glissando nocs-eval` on the written pickles gives the same numbers.
    write_results_pickles(results, tmp_path / "pickles", "real_test")
    for iou in ("legacy", "exact"):
        out = tmp_path / f"{iou}.json"
        assert main(["nocs-eval", str(tmp_path / "pickles"), "--iou", iou, "--json", str(out)]) == 0
        assert json.loads(out.read_text())["mAP"] == nocs_map_metrics(results)[iou]["mAP"]


def test_json_detection_files_read_as_the_pickles_and_a_missing_file_counts(real_test, tmp_path):
    root, truth, masks, detections = real_test
    first, second = sorted(detections)
    folder = tmp_path / "json"
    folder.mkdir()
    scene, name = first.split("/")[-2:]
    entries = [
        {"segmentation": rle_encode(m), "category_id": c, "score": s}
        for m, c, s in detections[first]
    ]
    entries[1] = {"segmentation": rle_encode(detections[first][1][0]), "category": "can"}
    (folder / f"{scene}_{name}.json").write_text(json.dumps(entries))
    results, counts = _oracle_results(root, truth, masks, folder)
    assert counts["left_out"] == {
        "images without a detection file (their objects count as missed)": 1
    }
    by_image = {r["image_id"]: r for r in results}
    assert by_image[first]["pred_class_ids"].tolist() == [BOTTLE, CAN, BOTTLE]
    assert by_image[first]["pred_scores"].tolist() == pytest.approx([0.9, 1.0, 0.95])
    assert len(by_image[second]["pred_class_ids"]) == 0
    assert len(by_image[second]["gt_class_ids"]) == 2  # still in the recall denominator


def test_each_detection_not_predicted_is_listed_with_its_reason(real_test, tmp_path):
    root, truth, masks, detections = real_test
    first, second = sorted(detections)
    folder = tmp_path / "json"
    folder.mkdir()
    for image, extra in ((first, {"category_id": 9}), (second, {"category_id": BOTTLE})):
        entries = [
            {"segmentation": rle_encode(m), "category_id": c, "score": s}
            for m, c, s in detections[image]
        ]
        entries.insert(1, {"segmentation": rle_encode(detections[image][0][0]), **extra})
        scene, name = image.split("/")[-2:]
        (folder / f"{scene}_{name}.json").write_text(json.dumps(entries))
    results, counts = _oracle_results(root, truth, masks, folder)
    scene, name = first.split("/")[-2:]
    assert counts["not_predicted"] == [
        {
            "file": str(folder / f"{scene}_{name}.json"),
            "image": first,
            "detection": 1,
            "reason": "detections with a class id outside 1..6",
        }
    ]
    assert counts["left_out"] == {"detections with a class id outside 1..6": 1}
    assert counts["files"] == 2 and counts["files_not_evaluated"] == []
    assert counts["detections"] == 4 + 2
    assert counts["predicted"] + len(counts["not_predicted"]) == counts["detections"]
    assert sum(len(r["pred_class_ids"]) for r in results) == counts["predicted"]


def test_bad_detection_files_are_named(real_test, tmp_path):
    root, _, masks, _ = real_test
    path = tmp_path / "results_test_scene_1_0000.pkl"
    with open(path, "wb") as handle:
        pickle.dump({"class_ids": np.array([1]), "rois": np.zeros((1, 4)), "scores": [1.0]}, handle)
    with pytest.raises(UserError, match=r"0000\.pkl: missing keys \['masks'\]"):
        read_mrcnn_pickle(path, (480, 640))
    with open(path, "wb") as handle:
        pickle.dump(
            {
                "class_ids": np.array([1]),
                "rois": np.zeros((1, 4)),
                "scores": np.array([1.0]),
                "masks": np.zeros((10, 10, 1), bool),
            },
            handle,
        )
    with pytest.raises(UserError, match=r"masks have shape \(10, 10, 1\), expected"):
        read_mrcnn_pickle(path, (480, 640))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no detection files"):
        open_folder(tmp_path / "empty")
    with pytest.raises(UserError, match="folder not found"):
        open_folder(tmp_path / "absent")


def _nocs_checkpoint(root: Path, path: Path) -> Path:
    """A randomly initialised tiny model with configs/nocs.yaml's training config (masked crops,
    as the paper), evaluated on real_test."""
    return write_untrained_checkpoint(path, _nocs_training_config(root), NOCS_CATEGORIES)


def _evaluate_on_detections(root: Path, tmp_path: Path):
    """``glissando evaluate`` of an untrained NOCS checkpoint on ``real_test`` with
    ``--detections`` and no path (the distributed detections' place under the root): returns
    the checkpoint, the command's arguments before ``--out``, the output folder and its
    metrics."""
    from glissando.cli import main

    checkpoint = _nocs_checkpoint(root, tmp_path / "model.ckpt")
    out = tmp_path / "eval"
    quick = ["--train-split", "none", "--no-occlusion", "--no-figures"]
    args = ["evaluate", str(checkpoint), "--data", str(root), "--split", "real_test", *quick]
    assert main([*args, "--out", str(out), "--detections"]) == 0
    return checkpoint, args, out, json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
def test_evaluate_on_detections_matches_nocs_eval(real_test, tmp_path):
    from glissando.cli import main
    from glissando.predict import Predictor
    from glissando.weights import load_training_checkpoint

    root, _, _, detections = real_test
    checkpoint, args, out, metrics = _evaluate_on_detections(root, tmp_path)
    section = metrics["detections"]
    assert section["source"] == str(root / "mrcnn_results/real_test")
    assert section["format"] == "mrcnn_pickle" and section["detections"] == 4
    pickles = sorted((out / "results_detections").glob("results_real_test_*.pkl"))
    assert len(pickles) == 2
    nocs_eval = tmp_path / "nocs_eval.json"
    assert main(["nocs-eval", str(out / "results_detections"), "--json", str(nocs_eval)]) == 0
    assert (
        json.loads(nocs_eval.read_text())["mAP"]
        == section["nocs_map"]["Glissando-Net"]["legacy"]["mAP"]
    )
    # The predictions are the model's on crops of the detected masks, with the detector's class.
    first = sorted(detections)[0]
    with open(pickles[0], "rb") as handle:
        result = pickle.load(handle)
    assert result["image_path"] == first
    assert result["pred_class_ids"].tolist() == [BOTTLE, CAN, BOTTLE]
    model, meta = load_training_checkpoint(checkpoint)
    expected = Predictor(model, meta).predict(
        root / f"{first}_color.png",
        REAL_K,
        masks=[m for m, _, _ in detections[first]],
    )
    for i, prediction in enumerate(expected):
        np.testing.assert_allclose(result["pred_RTs"][i, :3, 3], prediction.t, rtol=1e-5, atol=1e-6)
    report = (out / "report.md").read_text()
    assert "## NOCS mAP, ground-truth masks (the paper's protocol)" in report
    assert "## NOCS mAP, detections (the peers' protocol)" in report
    # Detections are a NOCS protocol, and a folder without detection files is refused before
    # anything is written.
    empty = tmp_path / "nothing"
    empty.mkdir()
    bad_out = tmp_path / "bad"
    assert main([*args, "--out", str(bad_out), "--detections", str(empty)]) == 2
    assert not bad_out.exists()


@pytest.mark.slow
def test_evaluate_on_detections_predicts_every_detection_given(real_test_wide, tmp_path):
    from glissando.evaluation.detections import NOT_EVALUATED_NO_TRUTH

    root, _, _, detections = real_test_wide
    _, _, out, metrics = _evaluate_on_detections(root, tmp_path)
    # The ground-truth-mask protocol keeps the image with the wide box: all 4 objects.
    assert metrics["summary"]["objects"] == 4
    assert metrics["summary"]["dropped"] == {} and metrics["summary"]["problems"] == []
    section = metrics["detections"]
    first = sorted(detections)[0]
    folder = root / "mrcnn_results/real_test"
    first_file = str(folder / f"results_test_{'_'.join(first.split('/')[-2:])}.pkl")
    assert section["files"] == 3 and section["images"] == 2
    assert section["detections"] == 5  # 4 in image 0000's file, 1 in image 0001's
    assert section["predicted"] == 4  # the wide-box detection included
    assert section["not_predicted"] == [
        {
            "file": first_file,
            "image": first,
            "detection": 3,
            "reason": "detections with an empty mask",
        }
    ]
    assert section["files_not_evaluated"] == [
        {
            "file": str(folder / "results_test_scene_9_0000.pkl"),
            "image": "scene_9_0000",
            "reason": NOT_EVALUATED_NO_TRUTH,
        }
    ]
    name = first.replace("/", "_")
    with open(out / "results_detections" / f"results_real_test_{name}.pkl", "rb") as handle:
        result = pickle.load(handle)
    assert result["pred_class_ids"].tolist() == [BOTTLE, CAN, BOTTLE]
    assert len(result["gt_class_ids"]) == 2
    report = (out / "report.md").read_text()
    assert "3 detection files (1 of them for images not evaluated" in report
    assert "2 images evaluated, with 5 detections in their files, 4 predicted" in report
    assert f"`{first_file}`, {first}, detection 3: detections with an empty mask" in report
