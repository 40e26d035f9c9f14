"""Pix3D loader on a fixture written by the test in the exact pix3d.json format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from glissando import geometry
from glissando.data.fixtures import BOX_FACES, box_vertices, write_pix3d_fixture
from glissando.data.pix3d import Pix3DDataset, index_pix3d
from glissando.errors import UserError

W, H = 480, 360


def _model():
    """An asymmetric object (a long box plus a side block at +x), centred, diagonal 1.

    Returns vertices, faces and the two boxes as ``[(centre (3,), half extents (3,))]``.
    """
    extents = np.array([0.3, 0.8, 0.45])
    extents /= np.linalg.norm(extents)
    block_half, block_centre = extents * [0.5, 0.3, 0.5] / 2, np.array([extents[0] * 0.6, 0.1, 0])
    vertices = np.concatenate([box_vertices(extents), box_vertices(2 * block_half) + block_centre])
    shift = (vertices.max(0) + vertices.min(0)) / 2
    scale = np.linalg.norm(vertices.max(0) - vertices.min(0))
    vertices = (vertices - shift) / scale
    boxes = [
        (-shift / scale, extents / 2 / scale),
        ((block_centre - shift) / scale, block_half / scale),
    ]
    return vertices, np.concatenate([BOX_FACES, BOX_FACES + 8]), boxes


def _on_boxes(points, boxes, frame):
    """Whether each point lies in one of the boxes mapped by ``frame`` (diagonal sign map)."""
    inside = np.zeros(len(points), bool)
    for centre, half in boxes:
        inside |= np.all(np.abs(points - frame @ centre) <= half + 1e-6, axis=1)
    return inside


@pytest.fixture(scope="module")
def pix3d_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("pix3d")
    vertices, faces, _ = _model()
    write_pix3d_fixture(
        root, {"model/chair/TEST/model.obj": ("chair", vertices, faces)}, 3, seed=1, size=(W, H)
    )
    entries = json.loads((root / "pix3d.json").read_text())
    bad = dict(entries[0], img="img/table/1749.jpg")
    missing = dict(entries[0], img="img/chair/9999.jpg")
    (root / "pix3d.json").write_text(json.dumps(entries + [bad, missing]))
    return root


def test_index_skips_known_bad_and_reports_missing(pix3d_root):
    index = index_pix3d(pix3d_root)
    assert len(index["instances"]) == 3
    assert index["dropped"] == {"known bad sample (mask does not match)": 1}
    assert index["problems"] == [{"file": "img/chair/9999.jpg", "reason": "file not found"}]
    for record in index["instances"]:
        R = np.asarray(record["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert record["s"] == 1.0 and record["category_id"] == 3


def test_projected_model_covers_the_mask(pix3d_root, tmp_path):
    dataset = Pix3DDataset(pix3d_root, cache=tmp_path, n_points=4000)
    assert len(dataset) == 3
    for i in range(len(dataset)):
        sample = dataset[i]
        assert sample["image"].shape == (3, 192, 256) and sample["mask"].shape == (192, 256)
        x = geometry.transform_points(
            sample["points"].numpy(), sample["R"].numpy(), sample["t"].numpy(), float(sample["s"])
        )
        uv = geometry.project_points(x, sample["K_crop"].numpy())
        px = np.rint(uv).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < 256) & (px[:, 1] >= 0) & (px[:, 1] < 192)
        mask = sample["mask"].numpy() > 0
        on_mask = np.zeros(len(px), bool)
        on_mask[inside] = mask[px[inside, 1], px[inside, 0]]
        assert on_mask.mean() > 0.97
        # ... and the projected cloud covers the mask (every mask pixel near a projected point).
        from scipy.spatial import cKDTree

        ys, xs = np.nonzero(mask)
        distance, _ = cKDTree(uv).query(np.stack([xs, ys], 1))
        assert np.mean(distance < 3.0) > 0.97
        # Canonical = diag(-1, 1, -1) @ Pix3D model (+x left -> +x right, +z inward -> outward):
        # every point lies on the boxes mapped that way, and not on the unmapped boxes.
        points = sample["points"].numpy().astype(np.float64)
        _, _, boxes = _model()
        assert _on_boxes(points, boxes, np.diag([-1.0, 1.0, -1.0])).all()
        assert not _on_boxes(points, boxes, np.eye(3)).all()


def test_split_file_selects_images(pix3d_root):
    # The fixture's S1 test split holds every third image: here image 1 of 0..2.
    index = index_pix3d(pix3d_root, "s1_test")
    assert [r["image"] for r in index["instances"]] == ["img/chair/0001.jpg"]
    train = index_pix3d(pix3d_root, "s1_train")
    assert [r["image"] for r in train["instances"]] == ["img/chair/0000.jpg", "img/chair/0002.jpg"]


def test_split_errors_name_the_split_and_the_file(pix3d_root, tmp_path):
    with pytest.raises(UserError, match="valid splits: s1_train, s1_test, s2_train, s2_test, all"):
        Pix3DDataset(pix3d_root, "s3_test")
    import shutil

    root = tmp_path / "pix3d"
    shutil.copytree(pix3d_root, root)
    (root / "pix3d_s2_test.json").unlink()
    with pytest.raises(UserError) as err:
        Pix3DDataset(root, "s2_test")
    assert str(root / "pix3d_s2_test.json") in str(err.value)
    assert "https://dl.fbaipublicfiles.com/meshrcnn/pix3d/pix3d_s2_test.json" in str(err.value)


def test_builder_refuses_options_it_cannot_honour(pix3d_root):
    from glissando.data.options import DatasetOptions
    from glissando.data.registry import build_dataset

    with pytest.raises(UserError, match=r"augment=True \(config key data.augment\)"):
        build_dataset("pix3d", pix3d_root, "all", DatasetOptions(augment=True))
    with pytest.raises(UserError, match="cache_windows"):
        build_dataset("pix3d", pix3d_root, "all", DatasetOptions(cache_windows=True))
    with pytest.raises(UserError, match=r"nocs_maps=True \(config key model.nocs_head\)"):
        build_dataset("pix3d", pix3d_root, "all", DatasetOptions(nocs_maps=True))
    occluded = build_dataset("pix3d", pix3d_root, "all", DatasetOptions(occlusion="top"))
    plain = build_dataset("pix3d", pix3d_root, "all", DatasetOptions())
    a, b = occluded[0], plain[0]
    rows = a["image"].shape[1] // 3
    assert float(a["image"][:, :rows].abs().sum()) == 0 and float(a["mask"][:rows].sum()) == 0
    assert float(b["image"][:, :rows].abs().sum()) > 0
    assert (a["image"][:, rows:] == b["image"][:, rows:]).all()


def test_doctor_on_pix3d(pix3d_root, tmp_path):
    from glissando.cli import main

    out = tmp_path / "pix3d.json"
    assert main(["data", "check", "pix3d", str(pix3d_root), "--json", str(out)]) == 1
    assert main(["data", "check", "pix3d", str(pix3d_root), "--split", "s1_test"]) == 0
    assert main(["data", "check", "pix3d", str(pix3d_root), "--split", "s9"]) == 2
    report = json.loads(out.read_text())
    assert len(report["instances"]) == 3 and report["counts"] == {"all": {"chair": 3}}
    assert report["problems"] == [{"file": "img/chair/9999.jpg", "reason": "file not found"}]
    first = report["instances"][0]
    assert first["model"] == "model/chair/TEST/model.obj" and first["s"] == 1.0
    assert np.asarray(first["K"])[0, 0] == pytest.approx(35.0 / 32 * W)


def test_malformed_pix3d_entries_are_problems_never_crashes(tmp_path):
    """The doctor's promise: a bad pix3d.json entry becomes a problem naming its index and what is
    wrong; the good entries are still indexed and the command exits 1, not with a traceback."""
    from glissando.cli import main

    root = tmp_path / "pix3d"
    write_pix3d_fixture(root)
    entries = json.loads((root / "pix3d.json").read_text())
    good = len(index_pix3d(root, "all")["instances"])
    bad = [
        5,
        "text",
        {"img": 3},
        dict(entries[0], img=None),
        dict(entries[1], mask=7),
        dict(entries[2], focal_length="long"),
        dict(entries[3], rot_mat=[[1, 0], [0, 1]]),
        dict(entries[4], bbox=None),
        dict(entries[5], trans_mat=[float("nan")] * 3),
        dict(entries[6], category="spaceship"),
    ]
    (root / "pix3d.json").write_text(json.dumps(entries + bad))
    index = index_pix3d(root, "all")
    assert len(index["instances"]) == good
    files = [p["file"] for p in index["problems"]]
    for k in range(len(entries), len(entries) + len(bad)):
        if k == len(entries) + 8:  # the NaN translation: a degenerate pose, named by its image
            assert entries[5]["img"] in files
            continue
        assert f"pix3d.json[{k}]" in files, k
    out = tmp_path / "report.json"
    code = main(["data", "check", "pix3d", str(root), "--no-cache", "--quiet", "--json", str(out)])
    assert code == 1
    assert len(json.loads(out.read_text())["instances"]) == good
