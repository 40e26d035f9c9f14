"""Objectron records written by the test with glissando's own TFRecord / Example writer."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image, ImageDraw
from scipy.spatial import ConvexHull

from glissando import geometry
from glissando.data.fixtures import random_rotation
from glissando.data.objectron import (
    UNIT_BOX,
    ObjectronDataset,
    decode_frame,
    index_objectron,
    make_frame_example,
)
from glissando.data.tfrecord import write_tfrecord

W, H = 480, 640
RAW = np.array([[1500.0, 0, 955.0], [0, 1490.0, 725.0], [0, 0, 1]])  # landscape 1920x1440


def _gl_pixels(points_gl):
    """OpenGL camera points (looking down -z) -> portrait pixels, written out by hand: the
    portrait image swaps the sensor axes and is 1/3 of its size."""
    fx, fy, cx, cy = RAW[1, 1] / 3, RAW[0, 0] / 3, RAW[1, 2] / 3, RAW[0, 2] / 3
    depth = -points_gl[:, 2]
    return np.stack([fx * points_gl[:, 0] / depth + cx, fy * -points_gl[:, 1] / depth + cy], 1)


def _frame(rng, n_instances, corrupt_2d=False):
    rotations, translations, scales, p2d, p3d = [], [], [], [], []
    canvas = Image.new("RGB", (W, H), (20, 20, 20))
    draw = ImageDraw.Draw(canvas)
    for k in range(n_instances):
        R = random_rotation(rng)
        t = np.array([(k - 0.5) * 0.25, rng.uniform(-0.1, 0.1), -rng.uniform(0.9, 1.3)])
        S = rng.uniform(0.08, 0.2, 3)
        corners = (UNIT_BOX * S) @ R.T + t
        uv = _gl_pixels(corners)
        hull = uv[1:][ConvexHull(uv[1:]).vertices]
        draw.polygon([tuple(p) for p in hull.tolist()], fill=(250, 250, 250))
        normalised = (uv + 0.5) / [W, H]
        if corrupt_2d:
            normalised = normalised + 0.1
        p2d.append(np.concatenate([normalised, -corners[:, 2:3]], 1))
        p3d.append(corners)
        rotations.append(R)
        translations.append(t)
        scales.append(S)
    buffer = io.BytesIO()
    canvas.save(buffer, format="PNG")
    data = make_frame_example(
        buffer.getvalue(),
        W,
        H,
        RAW,
        np.array(rotations),
        np.array(translations),
        np.array(scales),
        np.array(p2d),
        np.array(p3d),
        ["cup"] * n_instances,
    )
    return data, rotations, translations, scales


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    root = tmp_path_factory.mktemp("objectron")
    rng = np.random.default_rng(0)
    frames = [_frame(rng, 2) for _ in range(2)]
    (root / "cup").mkdir()
    write_tfrecord(root / "cup" / "cup_train-00000-of-00001", [f[0] for f in frames])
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
    write_tfrecord(tmp_path / "cup" / "cup_test-00001-of-00002", [_frame(rng, 1, True)[0]])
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
