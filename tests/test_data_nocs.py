"""NOCS loader on fixtures written in the exact on-disk format (glissando.data.fixtures)."""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from _crop_checks import mask_hit_fraction
from glissando import geometry
from glissando.data import nocs_index, nocs_layout
from glissando.data.crops import crop_and_resize_u8
from glissando.data.fixtures import render_boxes, write_nocs_fixture
from glissando.data.nocs import NOCSDataset
from glissando.data.nocs_index import build_index
from glissando.data.schema import SampleError, SkipBadSamples, collate, skip_bad_collate
from glissando.errors import UserError


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nocs")
    truth = write_nocs_fixture(root, "camera", "train", n_images=3, objects_per_image=3, seed=3)
    truth += write_nocs_fixture(root, "real", "train", n_images=2, objects_per_image=2, seed=4)
    return root, truth


def _truth_map(truth):
    return {(t["image"], t["instance_id"]): t for t in truth}


def _angle(R1, R2):
    return float(geometry.geodesic_angle_deg(np.asarray(R1), np.asarray(R2)))


@pytest.mark.parametrize("split", ["camera_train", "real_train"])
def test_derived_poses_match_rendered_truth(fixture_root, split, tmp_path):
    root, truth = fixture_root
    index = build_index(root, split, cache=tmp_path, progress=False, num_workers=2)
    expected = [t for t in truth if t["image"].startswith(nocs_layout.SPLITS[split].images)]
    assert index["problems"] == []
    assert len(index["instances"]) == len(expected)
    by_key = _truth_map(truth)
    for record in index["instances"]:
        true = by_key[(record["image"], record["instance_id"])]
        assert record["category"] == true["category"]
        # 8-bit NOCS maps and millimetre depth limit the accuracy to about 0.1 deg / 0.1 mm.
        assert _angle(record["R"], true["R"]) < 0.5
        assert np.linalg.norm(np.asarray(record["t"]) - true["t"]) < 0.005
        if split == "real_train":
            assert record["s"] == pytest.approx(true["s"], rel=1e-9)  # s = ||extents||, exact
            assert record["pose_source"] == "pnp" and record["fit_error"] < 1.0
        else:
            assert record["s"] == pytest.approx(true["s"], rel=0.01)
            assert record["pose_source"] == "umeyama"
        np.testing.assert_allclose(record["extents"], true["extents"], atol=1e-6)


def test_crops_project_the_cloud_onto_the_mask(fixture_root, tmp_path):
    root, truth = fixture_root
    by_key = _truth_map(truth)
    for split in ("camera_train", "real_train"):
        dataset = NOCSDataset(root, split, cache=tmp_path, n_points=512)
        assert len(dataset) > 0
        for i in range(len(dataset)):
            sample = dataset[i]
            record = dataset.records[i]
            true = by_key[(record["image"], record["instance_id"])]
            K = nocs_layout.CAMERA_K if split.startswith("camera") else nocs_layout.REAL_K
            _, _, alone = render_boxes([{**true, "id": 1}], K, (640, 480))
            if (alone > 0).sum() != record["mask_pixels"]:
                continue  # occluded by another box: not a clean check
            assert sample["image"].shape == (3, 128, 128) and sample["image"].dtype == torch.float32
            assert sample["points"].shape == (512, 3)
            hits = mask_hit_fraction(sample, sample["points"].numpy().astype(np.float64))
            assert hits >= 0.9, (record["image"], record["instance_id"], hits)


def test_windowed_crop_equals_full_frame_crop(fixture_root):
    root, _ = fixture_root
    from glissando.data.crops import pil_window

    pil = Image.open(root / "CAMERA/train/00000/0000_color.png")
    color = np.asarray(pil)
    rng = np.random.default_rng(0)
    for box in (
        [-30.0, -20.0, 90.0, 100.0],
        [600.5, 400.25, 700.0, 500.0],
        [100, 50, 300, 250],
        [700.0, 10.0, 800.0, 110.0],
    ):
        box = np.asarray(box) + rng.uniform(-0.5, 0.5, 4)
        slow = geometry.crop_and_resize(color.astype(np.float32), box, (64, 64)) / 255.0
        fast = crop_and_resize_u8(color, box, (64, 64))
        np.testing.assert_allclose(fast, slow, atol=1e-6)
        window, shifted = pil_window(pil, box)
        via_pil = geometry.crop_and_resize(window.astype(np.float32), shifted, (64, 64)) / 255.0
        np.testing.assert_allclose(via_pil, slow, atol=1e-6)


def test_index_cache_is_reused_and_invalidated(fixture_root, tmp_path, monkeypatch):
    root, _ = fixture_root
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    first = build_index(copy, "camera_train", cache=tmp_path / "c", progress=False)
    assert len(list((tmp_path / "c" / "index").glob("*.json"))) == 1

    def no_scan(*args, **kwargs):
        raise AssertionError("the cached index should have been used")

    monkeypatch.setattr(nocs_index, "_scan", no_scan)
    assert build_index(copy, "camera_train", cache=tmp_path / "c", progress=False) == first
    meta = copy / "CAMERA/train/00000/0001_meta.txt"
    meta.write_text(meta.read_text().splitlines()[0] + "\n")  # drop two instances
    monkeypatch.undo()
    second = build_index(copy, "camera_train", cache=tmp_path / "c", progress=False)
    assert len(second["instances"]) == len(first["instances"]) - 2


def test_bad_files_are_skipped_and_counted_or_raise_when_strict(fixture_root, tmp_path):
    root, _ = fixture_root
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    (copy / "CAMERA/train/00000/0000_mask.png").write_bytes(b"\x89PNG broken")
    (copy / "CAMERA/train/00000/0001_depth.png").write_bytes(b"junk")
    index = build_index(copy, "camera_train", use_cache=False, progress=False)
    files = sorted(p["file"] for p in index["problems"])
    assert files == ["CAMERA/train/00000/0000_mask.png", "CAMERA/train/00000/0001_depth.png"]
    assert len(index["instances"]) == 3  # only the third image survives
    with pytest.raises(SampleError, match="0000_mask.png"):
        NOCSDataset(copy, "camera_train", strict=True, cache=tmp_path / "c")
    dataset = NOCSDataset(copy, "camera_train", cache=tmp_path / "c", n_points=64)
    assert dataset.summary()["instances"] == 3 and sum(dataset.summary()["problems"].values()) == 2
    # A colour file corrupted after indexing: __getitem__ raises SampleError, the wrapper counts.
    (copy / "CAMERA/train/00000/0002_color.png").write_bytes(b"garbage")
    with pytest.raises(SampleError, match="0002_color.png"):
        dataset[0]
    batch = skip_bad_collate([SkipBadSamples(dataset)[i] for i in range(3)])
    assert batch is None


def test_spd_filter_drops_instances_with_little_depth(fixture_root, tmp_path):
    root, _ = fixture_root
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    depth_path = copy / "CAMERA/train/00000/0000_depth.png"
    depth = np.asarray(Image.open(depth_path)).copy()
    mask = np.asarray(Image.open(copy / "CAMERA/train/00000/0000_mask.png"))[:, :, 0]
    rows, cols = np.nonzero(mask == 1)
    keep = np.zeros(len(rows), bool)
    keep[:50] = True  # 50 valid-depth pixels left (< 64)
    depth[rows[~keep], cols[~keep], 0] = 32001 % 256
    depth[rows[~keep], cols[~keep], 1] = 32001 // 256
    Image.fromarray(depth).save(depth_path)
    on = build_index(copy, "camera_train", use_cache=False, progress=False)
    off = build_index(
        copy,
        "camera_train",
        nocs_layout.IndexOptions(spd_filter=False),
        use_cache=False,
        progress=False,
    )
    assert on["dropped"]["fewer than 64 valid-depth pixels"] == 1
    assert len(off["instances"]) == len(on["instances"]) + 1


def test_composed_depth_is_used_when_the_depth_png_is_missing(fixture_root, tmp_path):
    root, truth = fixture_root
    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    for path in (copy / "CAMERA/train").rglob("*_depth.png"):
        path.unlink()
    index = build_index(copy, "camera_train", use_cache=False, progress=False)
    assert index["problems"] == [] and len(index["instances"]) == 9
    by_key = _truth_map(truth)
    for record in index["instances"]:
        true = by_key[(record["image"], record["instance_id"])]
        assert _angle(record["R"], true["R"]) < 0.5


@pytest.mark.parametrize("where", ["top", "bottom", "left", "right", "centre"])
def test_occlusion_blanks_a_third(fixture_root, tmp_path, where):
    root, _ = fixture_root
    plain = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=0)[0]
    blocked = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=0, occlusion=where)[0]
    size, third = 128, 128 // 3
    region = np.zeros((size, size), bool)
    sl = {
        "top": np.s_[:third, :],
        "bottom": np.s_[size - third :, :],
        "left": np.s_[:, :third],
        "right": np.s_[:, size - third :],
        "centre": np.s_[third : 2 * third, third : 2 * third],
    }
    region[sl[where]] = True
    assert torch.all(blocked["image"][:, torch.from_numpy(region)] == 0)
    assert torch.all(blocked["mask"][torch.from_numpy(region)] == 0)
    outside = torch.from_numpy(~region)
    assert torch.equal(blocked["image"][:, outside], plain["image"][:, outside])
    assert "points" not in plain


def test_occlusion_block_geometry_on_the_full_image():
    """The paper's block is 1/3 of the original image's width or height; on a 640 x 480 frame:
    top = rows 0..159, left = columns 0..212, centre = rows 160..319 x columns 213..425. A crop
    sees the part of it that its pixel centres fall in (hand-computed cases)."""
    from glissando.data.augment import frame_block_in_crop, occlusion_block

    assert occlusion_block(480, 640, "top") == (slice(0, 160), slice(0, 640))
    assert occlusion_block(480, 640, "bottom") == (slice(320, 480), slice(0, 640))
    assert occlusion_block(480, 640, "left") == (slice(0, 480), slice(0, 213))
    assert occlusion_block(480, 640, "right") == (slice(0, 480), slice(427, 640))
    assert occlusion_block(480, 640, "centre") == (slice(160, 320), slice(213, 426))
    # The whole frame resized to 160 x 120 (4 frame pixels per crop pixel): crop row i has its
    # centre at frame y = 4 i + 1.5, inside the top block [-0.5, 159.5) for i <= 39.
    whole = np.array([-0.5, -0.5, 639.5, 479.5])
    rows, cols = frame_block_in_crop((640, 480), whole, (160, 120), "top")
    assert np.flatnonzero(rows).tolist() == list(range(40)) and cols.all()
    rows, cols = frame_block_in_crop((640, 480), whole, (160, 120), "centre")
    # Rows: 4 i + 1.5 in [159.5, 319.5) -> 40..79; columns: 4 j + 1.5 in [212.5, 425.5) -> 53..105.
    assert np.flatnonzero(rows).tolist() == list(range(40, 80))
    assert np.flatnonzero(cols).tolist() == list(range(53, 106))
    # A 128-pixel crop at scale 1 starting at frame pixel 100: rows 0..59 are frame rows 100..159.
    box = np.array([99.5, 99.5, 227.5, 227.5])
    rows, cols = frame_block_in_crop((640, 480), box, (128, 128), "top")
    assert np.flatnonzero(rows).tolist() == list(range(60)) and cols.all()
    rows, _ = frame_block_in_crop((640, 480), box + [0, 100, 0, 100], (128, 128), "top")
    assert not rows.any()  # a crop below the top third sees no block
    rows, cols = frame_block_in_crop((640, 480), box, (128, 128), "left")
    assert rows.all() and np.flatnonzero(cols).tolist() == list(range(113))  # frame cols ..212


@pytest.mark.parametrize("cache_windows", [False, True])
def test_occlusion_on_the_image_blanks_the_frame_block_in_the_crop(
    fixture_root, tmp_path, cache_windows
):
    from glissando.data.augment import frame_block_in_crop

    root, _ = fixture_root
    plain = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=0)
    blanked = 0
    for where in ("top", "left", "centre"):
        blocked = NOCSDataset(
            root,
            "camera_train",
            cache=tmp_path,
            n_points=0,
            occlusion=where,
            occlusion_on="image",
            cache_windows=cache_windows,
        )
        for index in range(len(plain)):
            a, b = plain[index], blocked[index]
            rows, cols = frame_block_in_crop((640, 480), a["crop_box"].numpy(), (128, 128), where)
            region = torch.from_numpy(np.outer(rows, cols))
            assert torch.all(b["image"][:, region] == 0) and torch.all(b["mask"][region] == 0)
            assert torch.equal(b["image"][:, ~region], a["image"][:, ~region])
            blanked += int(region.sum())
    assert blanked > 0  # some crops meet a block
    with pytest.raises(UserError, match="occlusion_on='frame'"):
        NOCSDataset(root, "camera_train", cache=tmp_path, n_points=0, occlusion_on="frame")


def test_augmentation_is_off_by_default_and_keeps_geometry(fixture_root, tmp_path):
    root, _ = fixture_root
    base = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=256)
    again = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=256)
    assert torch.equal(base[1]["image"], again[1]["image"])
    aug = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=256, augment=True, seed=5)
    a, b = aug[1], base[1]
    assert not torch.equal(a["image"], b["image"]) and not torch.equal(a["crop_box"], b["crop_box"])
    # K_crop follows the jittered box: the cloud still lands on the (jittered) mask crop.
    x = geometry.transform_points(
        a["points"].numpy(), a["R"].numpy(), a["t"].numpy(), float(a["s"])
    )
    uv = np.rint(geometry.project_points(x, a["K_crop"].numpy())).astype(int)
    inside = (uv >= 0).all(1) & (uv < 128).all(1)
    assert (a["mask"].numpy()[uv[inside, 1], uv[inside, 0]] > 0).mean() > 0.8


def test_dataloader_with_workers_and_hierarchy(fixture_root, tmp_path):
    root, _ = fixture_root
    hierarchy = dict(npoints=[128, 32], radii=[0.2, 0.4], nsamples=[16, 8])
    dataset = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=512, hierarchy=hierarchy)
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, num_workers=2, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["image"].shape == (4, 3, 128, 128) and batch["points"].shape == (4, 512, 3)
    assert batch["K_crop"].shape == (4, 3, 3) and len(batch["category"]) == 4
    assert batch["category_id"].dtype == torch.int64
    assert batch["hierarchy"]["fps"][0].shape == (4, 128)
    assert batch["hierarchy"]["group"][1].shape == (4, 32, 8)
    # Level 1's FPS indices index level 0's 128 points.
    assert int(batch["hierarchy"]["fps"][1].max()) < 128


def test_real_test_poses_from_gts_pickles(tmp_path):
    truth = write_nocs_fixture(tmp_path, "real", "test", n_images=1, objects_per_image=2, seed=8)
    # Add a distractor listed in the meta and drawn in the mask: it must not shift the order.
    meta = tmp_path / "Real/test/scene_1/0000_meta.txt"
    meta.write_text(meta.read_text() + "3 0 distractor_norm\n")
    rts = []
    for t in sorted(truth, key=lambda r: r["instance_id"]):
        rt = np.eye(4)
        rt[:3, :3], rt[:3, 3] = t["s"] * t["R"], t["t"] + 0.01  # offset: not derivable from files
        rts.append(rt)
    (tmp_path / "gts/real_test").mkdir(parents=True)
    with open(tmp_path / "gts/real_test/results_real_test_scene_1_0000.pkl", "wb") as handle:
        pickle.dump({"gt_RTs": np.stack(rts), "image_path": "Real/test/scene_1/0000"}, handle)
    index = build_index(tmp_path, "real_test", use_cache=False, progress=False)
    assert index["problems"] == []
    for record, t in zip(
        sorted(index["instances"], key=lambda r: r["instance_id"]),
        sorted(truth, key=lambda r: r["instance_id"]),
    ):
        assert record["pose_source"] == "gts"
        np.testing.assert_allclose(record["t"], t["t"] + 0.01, atol=1e-9)
        assert record["s"] == pytest.approx(t["s"], rel=1e-9)
        assert _angle(record["R"], t["R"]) < 1e-5


def test_reads_the_synthetic_generators_output(tmp_path):
    from glissando.io_pickle import restricted_load
    from glissando.synth import generate

    out = tmp_path / "synth"
    generate.generate_dataset(
        out,
        scenes_train=1,
        scenes_val=0,
        scenes_test=1,
        images_per_scene=1,
        instances_per_category=(1, 1, 1),
        seed=2,
    )
    for split in ("camera_train", "camera_test"):
        index = build_index(out, split, use_cache=False, progress=False)
        assert index["problems"] == [] and len(index["instances"]) > 0
        for record in index["instances"]:
            scene, name = record["image"].split("/")[-2:]
            short = split.split("_")[1]
            gts = restricted_load(out / "gts" / short / f"results_{short}_{scene}_{name}.pkl")
            ids = sorted(
                r["instance_id"] for r in index["instances"] if r["image"] == record["image"]
            )
            rt = gts["gt_RTs"][ids.index(record["instance_id"])]
            s_true = np.cbrt(np.linalg.det(rt[:3, :3]))
            assert record["class_id"] == gts["gt_class_ids"][ids.index(record["instance_id"])]
            assert _angle(record["R"], rt[:3, :3] / s_true) < 0.5
            assert np.linalg.norm(np.asarray(record["t"]) - rt[:3, 3]) < 0.002
            assert record["s"] == pytest.approx(s_true, rel=0.01)
        dataset = NOCSDataset(out, split, cache=tmp_path / "c", n_points=256)
        sample = dataset[0]
        assert sample["points"].shape == (256, 3) and sample["image"].shape == (3, 128, 128)


def test_spd_labels_and_val_handle_visibility(tmp_path):
    truth = write_nocs_fixture(
        tmp_path, "camera", "val", n_images=1, objects_per_image=2, seed=21, categories=("mug",)
    )
    base = tmp_path / "CAMERA/val/00000/0000"
    # gts/val pickle: handle_visibility in ascending mask-id order (mug images only).
    gts = {
        "gt_class_ids": np.array([6, 6]),
        "gt_RTs": np.stack([np.eye(4)] * 2),
        "handle_visibility": np.array([1, 0]),
        "image_path": "CAMERA/val/00000/0000",
    }
    (tmp_path / "gts/val").mkdir(parents=True)
    with open(tmp_path / "gts/val/results_val_00000_0000.pkl", "wb") as handle:
        pickle.dump(gts, handle)
    index = build_index(tmp_path, "camera_val", use_cache=False, progress=False)
    flags = {r["instance_id"]: r["handle_visible"] for r in index["instances"]}
    assert flags == {1: True, 2: False}
    assert all(r["pose_source"] == "umeyama" for r in index["instances"])
    # An SPD label file beside the image replaces the derived poses.
    R2 = np.eye(3)
    label = {
        "class_ids": np.array([6, 6]),
        "instance_ids": [1, 2],
        "model_list": ["a", "b"],
        "scales": np.array([0.5, 0.25]),
        "rotations": np.stack([truth[0]["R"], R2]),
        "translations": np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]),
        "bboxes": np.zeros((2, 4)),
    }
    with open(f"{base}_label.pkl", "wb") as handle:
        pickle.dump(label, handle)
    index = build_index(tmp_path, "camera_val", use_cache=False, progress=False)
    by_id = {r["instance_id"]: r for r in index["instances"]}
    assert by_id[2]["pose_source"] == "spd_label" and by_id[2]["s"] == 0.25
    np.testing.assert_allclose(by_id[2]["t"], [0.1, 0.0, 1.0])
    off = build_index(
        tmp_path,
        "camera_val",
        nocs_layout.IndexOptions(use_spd_labels=False),
        use_cache=False,
        progress=False,
    )
    assert all(r["pose_source"] == "umeyama" for r in off["instances"])


def test_hierarchy_is_unbatched_and_cached_per_model(fixture_root, tmp_path, monkeypatch):
    import glissando.ops as ops

    calls = []

    def fake_hierarchy(xyz, npoints, radii, nsamples, start=0):
        # Unbatched output (n_i,) / (n_i, k_i), as for an (N, 3) input.
        calls.append(np.asarray(xyz).shape)
        return {
            "fps": [np.arange(n) for n in npoints],
            "group": [np.zeros((n, k), np.int64) for n, k in zip(npoints, nsamples)],
        }

    monkeypatch.setattr(ops, "build_point_hierarchy", fake_hierarchy, raising=False)
    root, _ = fixture_root
    spec = dict(npoints=[64, 16], radii=[0.2, 0.4], nsamples=[8, 4])
    dataset = NOCSDataset(root, "camera_train", cache=tmp_path, n_points=256, hierarchy=spec)
    first, again = dataset[0], dataset[0]
    assert [a.shape for a in first["hierarchy"]["fps"]] == [(64,), (16,)]
    assert [a.shape for a in first["hierarchy"]["group"]] == [(64, 8), (16, 4)]
    assert again["hierarchy"] is first["hierarchy"] and calls == [(256, 3)]
    batch = collate([dataset[0], dataset[1]])
    assert batch["hierarchy"]["group"][1].shape == (2, 16, 4)


def test_mask_background_blacks_out_everything_but_the_object(fixture_root, tmp_path):
    root, _ = fixture_root
    kwargs = dict(cache=tmp_path, n_points=0)
    for index in range(3):
        plain = NOCSDataset(root, "camera_train", **kwargs)[index]
        masked = NOCSDataset(root, "camera_train", mask_background=True, **kwargs)[index]
        inside = plain["mask"] > 0
        assert 0 < int(inside.sum()) < inside.numel()
        assert torch.all(masked["image"][:, ~inside] == 0)
        assert torch.equal(masked["image"][:, inside], plain["image"][:, inside])
        # The background was not black to begin with (the test would pass vacuously).
        assert plain["image"][:, ~inside].abs().sum() > 0
    # Also after colour jitter (applied first: the background stays exactly 0).
    jittered = NOCSDataset(root, "camera_train", mask_background=True, augment=True, **kwargs)[0]
    assert torch.all(jittered["image"][:, jittered["mask"] == 0] == 0)


def test_the_model_config_decides_the_masking_of_every_split(fixture_root, tmp_path):
    from glissando.errors import UserError
    from glissando.model import GlissandoConfig
    from glissando.train.config import DEFAULT_CONFIG
    from glissando.train.data import build_dataset

    root, _ = fixture_root
    data_cfg = dict(DEFAULT_CONFIG["data"], dataset="nocs", root=str(root))
    masked_cfg = GlissandoConfig.tiny().replace(input_masked=True)
    for training in (True, False):
        dataset = build_dataset(data_cfg, "camera_train", masked_cfg, training)
        assert dataset.mask_background
    plain = build_dataset(data_cfg, "camera_train", GlissandoConfig.tiny(), False)
    assert not plain.mask_background
    with pytest.raises(UserError, match="input_masked"):
        build_dataset(dict(data_cfg, dataset="objectron"), "train", masked_cfg, False)


@pytest.mark.parametrize("augment", [False, True])
def test_cached_windows_give_the_same_samples(fixture_root, tmp_path, augment):
    root, _ = fixture_root
    kwargs = dict(cache=tmp_path, n_points=0, augment=augment, seed=7, mask_background=True)
    plain = NOCSDataset(root, "camera_train", **kwargs)
    cached = NOCSDataset(root, "camera_train", cache_windows=True, **kwargs)
    assert len(cached) == len(plain) > 3
    for epoch in range(3):  # later epochs read the cache, with new jitter when augmenting
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for index in range(len(plain)):
            a, b = plain[index], cached[index]
            for key in ("image", "mask", "K_crop", "crop_box"):
                torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-6, msg=key)
    assert len(cached._windows) == len(cached)
    # The windows are the objects' neighbourhoods, not whole frames.
    frame = Image.open(root / f"{cached.records[0]['image']}_color.png").size
    assert all(
        w[0].shape[0] * w[0].shape[1] < frame[0] * frame[1] for w in cached._windows.values()
    )


def test_cached_windows_reach_every_jittered_box(fixture_root, tmp_path):
    """Extreme jitter: a window too small for the jittered box would crop differently."""
    root, _ = fixture_root
    kwargs = dict(cache=tmp_path, n_points=0, augment=True, box_jitter=0.45, color_jitter=0.0)
    plain = NOCSDataset(root, "camera_train", **kwargs)
    cached = NOCSDataset(root, "camera_train", cache_windows=True, **kwargs)
    for epoch in range(6):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for index in range(len(plain)):
            torch.testing.assert_close(
                cached[index]["image"], plain[index]["image"], atol=1e-6, rtol=0
            )


def _nocs_reprojection_px(sample) -> np.ndarray:
    """Pixel distance between each visible pixel's centre and the projection of its NOCS-map
    point posed by the sample's label (``s R x + t``, ``K_crop``)."""
    mask = sample["mask"].numpy() > 0.5
    rows, cols = np.nonzero(mask)
    points = sample["nocs"].numpy()[:, rows, cols].T.astype(np.float64)
    cam = float(sample["s"]) * points @ sample["R"].numpy().T + sample["t"].numpy()
    uvw = cam @ sample["K_crop"].numpy().astype(np.float64).T
    return np.linalg.norm(uvw[:, :2] / uvw[:, 2:] - np.stack([cols, rows], 1), axis=1)


@pytest.mark.parametrize("split", ["camera_train", "real_train"])
def test_nocs_maps_land_on_their_pixels_under_the_label(fixture_root, tmp_path, split):
    root, _ = fixture_root
    dataset = NOCSDataset(root, split, cache=tmp_path, n_points=0, image_size=64, nocs_maps=True)
    plain = NOCSDataset(root, split, cache=tmp_path, n_points=0, image_size=64)
    assert "nocs" not in plain[0]
    for i in range(len(dataset)):
        sample = dataset[i]
        assert sample["nocs"].shape == (3, 64, 64) and sample["nocs"].dtype == torch.float32
        mask = sample["mask"].numpy() > 0.5
        assert np.all(sample["nocs"].numpy()[:, ~mask] == 0)
        # Centred coordinates of a unit-diagonal shape.
        assert np.abs(sample["nocs"].numpy()).max() <= 0.5
        # 8-bit maps of 64-pixel crops: well within a pixel (a wrong frame, flip or offset
        # would be off by many pixels).
        assert np.median(_nocs_reprojection_px(sample)) < 0.5, (split, i)


def test_nocs_maps_are_the_same_from_the_window_cache(fixture_root, tmp_path):
    root, _ = fixture_root
    options = dict(cache=tmp_path, n_points=0, image_size=48, nocs_maps=True, augment=True)
    cached = NOCSDataset(root, "camera_train", cache_windows=True, **options)
    direct = NOCSDataset(root, "camera_train", **options)
    for epoch in (0, 3):
        cached.set_epoch(epoch)
        direct.set_epoch(epoch)
        for i in range(len(direct)):
            torch.testing.assert_close(cached[i]["nocs"], direct[i]["nocs"], rtol=0, atol=0)
    batch = collate([direct[0], direct[1]])
    assert batch["nocs"].shape == (2, 3, 48, 48)


def test_a_frame_without_its_nocs_map_is_a_bad_sample_naming_the_file(fixture_root, tmp_path):
    root, _ = fixture_root
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    dataset = NOCSDataset(copy, "camera_train", cache=tmp_path, n_points=0, nocs_maps=True)
    first = [i for i, r in enumerate(dataset.records) if r["image"].endswith("00000/0000")]
    assert first
    # Gone after indexing (CAMERA's index reads the maps; REAL275 test's comes from gts).
    (copy / "CAMERA/train/00000/0000_coord.png").unlink()
    with pytest.raises(SampleError, match="0000_coord.png"):
        dataset[first[0]]
