"""Pix3D loader on a fixture written by the test in the exact pix3d.json format."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image, ImageDraw

from glissando import geometry
from glissando.data.fixtures import BOX_FACES, box_vertices, random_rotation, write_obj
from glissando.data.pix3d import Pix3DDataset, index_pix3d

W, H = 480, 360


def _pix3d_project(X, rot, trans, f):
    """FORMATS 2, literally: Xc = rot X + trans; u = -f x/z + W/2; v = -f y/z + H/2."""
    Xc = X @ rot.T + trans
    return np.stack([-f * Xc[:, 0] / Xc[:, 2] + W / 2, -f * Xc[:, 1] / Xc[:, 2] + H / 2], 1)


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
    rng = np.random.default_rng(1)
    vertices, faces, _ = _model()
    write_obj(root / "model/chair/TEST/model.obj", vertices, faces)
    entries = []
    for number in range(3):
        rot = random_rotation(rng)
        trans = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), 2.2])
        focal = 35.0
        f = focal / 32 * W
        uv = _pix3d_project(vertices, rot, trans, f)
        mask = Image.new("L", (W, H), 0)
        draw = ImageDraw.Draw(mask)
        for face in faces:
            draw.polygon([tuple(p) for p in uv[face].tolist()], fill=255)
        (root / "mask/chair").mkdir(parents=True, exist_ok=True)
        (root / "img/chair").mkdir(parents=True, exist_ok=True)
        mask.save(root / f"mask/chair/{number:04d}.png")
        color = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        Image.fromarray(color).save(root / f"img/chair/{number:04d}.jpg")
        m = np.asarray(mask) > 0
        ys, xs = np.nonzero(m)
        entries.append(
            {
                "img": f"img/chair/{number:04d}.jpg",
                "category": "chair",
                "img_size": [W, H],
                "2d_keypoints": [],
                "mask": f"mask/chair/{number:04d}.png",
                "img_source": "test",
                "model": "model/chair/TEST/model.obj",
                "model_raw": "",
                "model_source": "test",
                "3d_keypoints": "",
                "voxel": "",
                "rot_mat": rot.tolist(),
                "trans_mat": trans.tolist(),
                "focal_length": focal,
                "cam_position": [0, 0, 0],
                "inplane_rotation": 0.0,
                "truncated": False,
                "occluded": False,
                "slightly_occluded": False,
                "bbox": [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())],
            }
        )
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


def test_split_file_selects_images(pix3d_root, tmp_path):
    split = {
        "images": [{"id": 1, "file_name": "img/chair/0001.jpg", "height": H, "width": W}],
        "categories": [],
        "annotations": [],
    }
    path = tmp_path / "pix3d_s1_test.json"
    path.write_text(json.dumps(split))
    index = index_pix3d(pix3d_root, path)
    assert [r["image"] for r in index["instances"]] == ["img/chair/0001.jpg"]


def test_doctor_on_pix3d(pix3d_root, tmp_path):
    from glissando.cli import main

    out = tmp_path / "pix3d.json"
    assert main(["data", "check", "pix3d", str(pix3d_root), "--json", str(out)]) == 1
    report = json.loads(out.read_text())
    assert len(report["instances"]) == 3 and report["counts"] == {"all": {"chair": 3}}
    assert report["problems"] == [{"file": "img/chair/9999.jpg", "reason": "file not found"}]
    first = report["instances"][0]
    assert first["model"] == "model/chair/TEST/model.obj" and first["s"] == 1.0
    assert np.asarray(first["K"])[0, 0] == pytest.approx(35.0 / 32 * W)
