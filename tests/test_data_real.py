"""NOCS loader and doctor on the real sample files in ../shared/data/nocs-samples."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from _crop_checks import mask_hit_fraction
from glissando import geometry

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "nocs-samples"
pytestmark = [
    pytest.mark.real_data,
    pytest.mark.skipif(
        not DATA.is_dir(),
        reason=f"real NOCS samples not found at {DATA} "
        "(../shared/data is only present in the project's CI checkout)",
    ),
]
CAMERA_K = np.array([[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def indexes(tmp_path_factory):
    from glissando.data.nocs_index import build_index

    cache = tmp_path_factory.mktemp("cache")
    return {
        split: build_index(DATA, split, cache=cache, progress=False)
        for split in ("camera_train", "real_train")
    }


def test_camera_poses_equal_direct_umeyama_and_extents(indexes):
    base = DATA / "CAMERA/train/00000/0000"
    # Decode independently of glissando.data.io (docs/formats.md 1.2).
    mask = np.asarray(Image.open(f"{base}_mask.png"))[:, :, 0]
    coord = np.asarray(Image.open(f"{base}_coord.png"))[:, :, :3] / 255.0
    coord[:, :, 2] = 1 - coord[:, :, 2]
    raw = np.asarray(Image.open(f"{base}_depth.png")).astype(np.int64)
    depth_mm = raw[:, :, 1] * 256 + raw[:, :, 0]
    depth_mm[depth_mm == 32001] = 0
    instances = indexes["camera_train"]["instances"]
    assert sorted(r["instance_id"] for r in instances) == [2, 3, 4, 9]
    for record in instances:
        sel = (mask == record["instance_id"]) & (depth_mm > 0)
        v, u = np.nonzero(sel)
        z = depth_mm[v, u] / 1000.0
        cam = np.stack([(u - 319.5) * z / 577.5, (v - 239.5) * z / 577.5, z], 1)
        s, R, t = geometry.umeyama(coord[v, u] - 0.5, cam)
        assert record["s"] == pytest.approx(s, rel=1e-6)  # float32 NOCS decode
        np.testing.assert_allclose(record["R"], R, atol=1e-6)
        np.testing.assert_allclose(record["t"], t, atol=1e-6)
        # Normalised extents (bbox.txt) against 2 max|coord - 0.5| over the visible pixels: the
        # 8-bit NOCS map quantises to 1/255, so they agree to ~0.004 when the extremes are
        # visible; an occluded object shows less of itself (instance 9 here: 0.013 short on y),
        # never more.
        inst = mask == record["instance_id"]
        measured = 2 * np.abs(coord[inst] - 0.5).max(axis=0)
        assert np.all(measured <= np.asarray(record["extents"]) + 0.004)
        if record["instance_id"] != 9:
            np.testing.assert_allclose(record["extents"], measured, atol=0.0042)


def test_real_train_scale_is_norm_of_extents_and_pnp_reprojects(indexes):
    instances = indexes["real_train"]["instances"]
    assert len(instances) == 5
    for record in instances:
        name = record["model"][: -len(".obj")]
        extents = np.loadtxt(DATA / f"{name}.txt")
        assert record["s"] == pytest.approx(float(np.linalg.norm(extents)), rel=1e-12)
        assert record["pose_source"] == "pnp"
        assert record["fit_error"] < 1.0  # median reprojection of the coord map, pixels


def test_crops_project_onto_masks_and_missing_meshes_are_counted(tmp_path):
    from glissando.data.nocs import NOCSDataset

    for split, expected, missing in (("camera_train", 2, 2), ("real_train", 1, 4)):
        dataset = NOCSDataset(DATA, split, cache=tmp_path, n_points=1024)
        assert len(dataset) == expected
        assert dataset.summary()["dropped"]["mesh missing (points requested)"] == missing
        for i in range(len(dataset)):
            sample = dataset[i]
            hits = mask_hit_fraction(sample, sample["points"].numpy())
            assert hits >= 0.9, (split, sample["category"], hits)


def test_doctor_json_on_real_samples(tmp_path, capsys):
    from glissando.cli import main

    out = tmp_path / "report.json"
    code = main(["data", "check", "nocs", str(DATA), "--json", str(out), "--quiet", "--no-cache"])
    assert code == 1  # the sample lacks some meshes: reported as problems
    report = json.loads(out.read_text())
    assert len(report["instances"]) == 9
    first = next(
        r
        for r in report["instances"]
        if r["image"] == "CAMERA/train/00000/0000" and r["instance_id"] == 2
    )
    assert first["category"] == "bottle"
    assert first["model"] == "obj_models/train/02876657/ab6792cddc7c4c83afbf338b16b43f53/model.obj"
    np.testing.assert_allclose(first["K"], CAMERA_K)
    R = np.asarray(first["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    reasons = {(p["file"], p["reason"]) for p in report["problems"]}
    assert ("obj_models/real_train/mug2_scene3_norm.obj", "mesh file not found") in reasons
    assert "camera_train" in capsys.readouterr().out
