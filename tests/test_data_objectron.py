"""Objectron records written by the test with glissando's own TFRecord / Example writer."""

from __future__ import annotations

import numpy as np
import pytest

from glissando import geometry
from glissando.data.fixtures import (
    OBJECTRON_IMAGE_SIZE,
    objectron_frame,
    write_objectron_fixture,
)
from glissando.data.objectron import UNIT_BOX, ObjectronDataset, decode_frame, index_objectron
from glissando.data.tfrecord import write_tfrecord
from glissando.errors import UserError

W, H = OBJECTRON_IMAGE_SIZE


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    root = tmp_path_factory.mktemp("objectron")
    frames = write_objectron_fixture(root, splits=("train",))["train"]
    return root, frames


def test_decode_converts_pose_and_intrinsics(records):
    _, frames = records
    data, rotations, translations, scales = frames[0]
    frame = decode_frame(data)
    assert frame["image"].shape == (H, W, 3)
    flip = np.diag([1.0, -1.0, -1.0])
    for inst, R_gl, t_gl, S in zip(frame["instances"], rotations, translations, scales):
        np.testing.assert_allclose(inst["R"], flip @ R_gl, atol=1e-6)
        np.testing.assert_allclose(inst["t"], flip @ t_gl, atol=1e-6)
        assert inst["s"] == pytest.approx(np.linalg.norm(S), rel=1e-6)
        assert np.linalg.norm(inst["extents"]) == pytest.approx(1.0)
        assert np.linalg.det(inst["R"]) == pytest.approx(1.0, abs=1e-5)
        # The converted pose and intrinsics reproduce point_2d (float32 storage: ~1e-4 px).
        assert inst["reprojection_px"] < 0.01
        corners = inst["s"] * (UNIT_BOX * inst["extents"]) @ inst["R"].T + inst["t"]
        assert np.all(corners[:, 2] > 0)  # in front of the OpenCV camera


def test_dataset_crops_and_box_masks(records):
    root, _ = records
    dataset = ObjectronDataset(root, "train")
    assert len(dataset) == 4 and dataset.summary()["per_category"] == {"cup": 4}
    for i in range(len(dataset)):
        sample = dataset[i]
        assert "points" not in sample and sample["symmetric"] is True
        # The crop's bright region (the drawn box hull) coincides with the projected-box mask.
        bright = sample["image"].numpy().mean(0) > 0.5
        mask = sample["mask"].numpy() > 0
        iou = (bright & mask).sum() / (bright | mask).sum()
        assert iou > 0.9
        corners = float(sample["s"]) * (UNIT_BOX[1:] * sample["extents"].numpy())
        uv = geometry.project_points(
            geometry.transform_points(corners, sample["R"].numpy(), sample["t"].numpy()),
            sample["K_crop"].numpy(),
        )
        assert np.all((uv > -1) & (uv < 129))  # the whole box is inside the crop
        np.testing.assert_allclose(sample["keypoints_2d"].numpy()[1:], uv, atol=0.01)


def test_bad_records_are_reported_not_raised(records, tmp_path):
    root, frames = records
    rng = np.random.default_rng(5)
    good = (root / "cup" / "cup_train-00000-of-00001").read_bytes()
    broken = bytearray(good)
    broken[40] ^= 0x55
    (tmp_path / "cup").mkdir()
    (tmp_path / "cup" / "cup_test-00000-of-00002").write_bytes(bytes(broken))
    write_tfrecord(
        tmp_path / "cup" / "cup_test-00001-of-00002", [objectron_frame(rng, 1, corrupt_2d=True)[0]]
    )
    index = index_objectron(tmp_path, "test")
    reasons = sorted(p["reason"] for p in index["problems"])
    assert len(reasons) == 2 and "CRC mismatch" in reasons[0]
    assert "point_2d disagrees" in reasons[1]
    assert index["instances"] == []


def test_doctor_on_objectron(records, tmp_path):
    import json

    from glissando.cli import main

    root, _ = records
    out = tmp_path / "o.json"
    assert main(["data", "check", "objectron", str(root), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert len(report["instances"]) == 4 and report["problems"] == []
    assert report["instances"][0]["category"] == "cup"


def test_splits_categories_and_refused_options(records, tmp_path):
    from glissando.data.options import DatasetOptions
    from glissando.data.registry import build_dataset

    root, _ = records
    with pytest.raises(UserError, match="valid splits: train, test, all"):
        ObjectronDataset(root, "val")
    with pytest.raises(UserError, match=r"no Objectron record files \(\*_test-\*\)"):
        ObjectronDataset(root, "test")
    assert len(ObjectronDataset(root, "train", categories=["cup"])) == 4
    assert len(ObjectronDataset(root, "train", categories=["shoe"])) == 0
    with pytest.raises(UserError, match="unknown Objectron categories"):
        ObjectronDataset(root, "train", categories=["mug"])
    for option in (
        {"num_points": 2048},
        {"mask_background": True},
        {"augment": True},
        {"cache_windows": True},
        {"nocs_maps": True},
    ):
        name = next(iter(option))
        with pytest.raises(UserError, match=f"cannot honour {name}="):
            build_dataset("objectron", root, "train", DatasetOptions(**option))
    occluded = build_dataset("objectron", root, "train", DatasetOptions(occlusion="left"))[0]
    cols = occluded["image"].shape[2] // 3
    assert float(occluded["image"][:, :, :cols].abs().sum()) == 0
    assert float(occluded["mask"][:, :cols].sum()) == 0
