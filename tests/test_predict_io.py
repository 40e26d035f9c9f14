"""Files of inference: COCO RLE, detection JSON, label masks and PLY (glissando.predict)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from glissando.errors import UserError
from glissando.predict_io import (
    masks_from_label_image,
    read_detections,
    rle_decode,
    rle_encode,
    write_ply,
)


def _naive_runs(mask: np.ndarray) -> list[int]:
    """Run lengths over the column-major mask, starting with background, one pixel at a time."""
    runs, current, length = [], False, 0
    for value in mask.T.reshape(-1):
        if bool(value) == current:
            length += 1
        else:
            runs.append(length)
            current, length = bool(value), 1
    runs.append(length)
    return runs


def _random_mask(rng, height, width) -> np.ndarray:
    mask = np.zeros((height, width), dtype=bool)
    for _ in range(rng.integers(1, 5)):
        y0, x0 = rng.integers(0, height), rng.integers(0, width)
        mask[y0 : y0 + rng.integers(1, height + 1), x0 : x0 + rng.integers(1, width + 1)] = True
    mask ^= rng.random((height, width)) < 0.05  # speckle: many short runs
    return mask


@pytest.mark.parametrize(("height", "width"), [(1, 1), (3, 5), (17, 11), (64, 80), (480, 640)])
def test_rle_round_trips_compressed_and_uncompressed(height, width):
    rng = np.random.default_rng(height * width)
    for _ in range(3):
        mask = _random_mask(rng, height, width)
        uncompressed = rle_encode(mask, compressed=False)
        assert uncompressed["counts"] == _naive_runs(mask)
        assert uncompressed["size"] == [height, width]
        compressed = rle_encode(mask, compressed=True)
        assert isinstance(compressed["counts"], str)
        hw = (height, width)
        np.testing.assert_array_equal(rle_decode(uncompressed, hw), mask)
        np.testing.assert_array_equal(rle_decode(compressed, hw), mask)
        np.testing.assert_array_equal(rle_decode(json.loads(json.dumps(compressed)), hw), mask)


# A 50x70 mask's compressed RLE as written by pycocotools (quoted in the README of the public
# repository armengot/COCOtoolsFORK): a real encoder's output, not ours.
PYCOCOTOOLS_50x70 = (
    "0g05b08J4M2N2NA^O1`0OCO=0E090H080IO68DH;>@C>a0_O_O`0j0OWOF<:CM72I24NL43JM92FN;1ENKO72L0LO91J"
    "0MO92INO0NO122OO0M031O000NO31OO11MO40N011MO41MO21L06OL021L06OL021L06OL021L060J040L060J040L060"
    "J040L060J040L060J040L060J040L060KO31L060KO31L06OL021L06OL021L06OL021MO41MO21MO40N100NO310O00M"
    "0310O00NO1220NO92IONO91KOMO72M0<1EO:2GN63KM34OLM73JF<;=1G_O_Ob0=AC`07EH=1IO71H090F0:1DO>1_O1b"
    "0>2N2N3L6H]O"
)


def test_rle_decodes_a_string_written_by_pycocotools():
    mask = rle_decode({"size": [50, 70], "counts": PYCOCOTOOLS_50x70}, (50, 70))
    assert mask.shape == (50, 70) and mask.any() and not mask.all()
    # The same string read as bytes, as pycocotools returns it, decodes the same.
    bytes_rle = {"size": [50, 70], "counts": PYCOCOTOOLS_50x70.encode()}
    np.testing.assert_array_equal(rle_decode(bytes_rle, (50, 70)), mask)
    assert rle_encode(mask)["counts"] == PYCOCOTOOLS_50x70


def test_rle_column_major_order():
    mask = np.array([[0, 1], [0, 1], [1, 0]], dtype=bool)  # column 0: 0 0 1, column 1: 1 1 0
    assert rle_encode(mask, compressed=False)["counts"] == [2, 3, 1]
    np.testing.assert_array_equal(rle_decode({"size": [3, 2], "counts": [2, 3, 1]}, (3, 2)), mask)


@pytest.mark.parametrize(
    ("rle", "message"),
    [
        ({"size": [2, 2], "counts": [1, 1]}, "sum to 2"),
        ({"size": [2, 2], "counts": [1, -1, 4]}, "non-negative"),
        ({"size": [2], "counts": [4]}, "size"),
        ({"counts": [4]}, "COCO RLE"),
        ({"size": [2, 2], "counts": "\x7f"}, "invalid"),
        ({"size": [2, 2], "counts": [1.5, 2.5]}, "must be integers"),
        ({"size": [2, 2], "counts": {"a": 1}}, "list of run lengths or a compressed string"),
        ({"size": [None, 2], "counts": [4]}, r"'size' must be \[H, W\], two integers"),
        ({"size": ["abc", "def"], "counts": [4]}, r"'size' must be \[H, W\], two integers"),
        ({"size": [True, 2], "counts": [4]}, "two integers"),
        ({"size": [2, 3], "counts": [6]}, r"RLE size 3x2 \(W x H\) does not match .* 2x2"),
        ({"size": [2, 2], "counts": "1"}, "runs do not cover H\\*W = 4"),  # ends early
        ({"size": [2, 2], "counts": "9"}, "invalid RLE for a 2x2 mask"),  # runs past the end
        ({"size": [2, 2], "counts": "0P"}, "invalid compressed RLE"),  # ends inside a count
    ],
)
def test_bad_rle_is_rejected(rle, message):
    with pytest.raises(UserError, match=message):
        rle_decode(rle, (2, 2))


def test_rle_size_is_checked_against_the_image_before_any_allocation():
    """A 200000 x 200000 RLE (37 GiB decoded) on a 60 x 80 image is refused from its size,
    before anything of its size is allocated."""
    import tracemalloc

    rle = {"size": [200_000, 200_000], "counts": [200_000 * 200_000]}
    tracemalloc.start()
    try:
        with pytest.raises(UserError, match="RLE size 200000x200000 .* does not match"):
            rle_decode(rle, (60, 80))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10_000_000


def test_read_detections_boxes_rle_and_mask_files(tmp_path):
    height, width = 60, 80
    mask_a = np.zeros((height, width), bool)
    mask_a[10:20, 30:50] = True
    mask_b = np.zeros((height, width), bool)
    mask_b[40:55, 5:25] = True
    Image.fromarray(mask_b.astype(np.uint8) * 255).save(tmp_path / "b.png")
    detections = [
        {"bbox": [10, 5, 20, 30], "category_id": 6, "score": 0.75},
        {"bbox": [0, 0, 1, 1], "segmentation": rle_encode(mask_a), "category_id": 2},
        {"segmentation": rle_encode(mask_a, compressed=False), "category": "can"},
        {"segmentation": "b.png"},
    ]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(detections))
    out = read_detections(path, (height, width))
    # COCO bbox corner (x, y) = pixel edge at x - 0.5 in the library's convention.
    np.testing.assert_allclose(out[0].box, [9.5, 4.5, 29.5, 34.5])
    assert out[0].category_id == 6 and out[0].score == 0.75 and out[0].mask is None
    np.testing.assert_allclose(out[1].box, [29.5, 9.5, 49.5, 19.5])  # the mask wins over bbox
    np.testing.assert_array_equal(out[1].mask, mask_a)
    assert out[2].category == "can" and out[2].category_id is None
    np.testing.assert_allclose(out[3].box, [4.5, 39.5, 24.5, 54.5])
    wrapped = tmp_path / "wrapped.json"
    wrapped.write_text(json.dumps({"detections": detections[:1]}))
    assert len(read_detections(wrapped, (height, width))) == 1


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"category_id": 1}, "needs a 'bbox' or a 'segmentation'"),
        ({"bbox": [70, 10, 30, 10]}, "not inside"),
        ({"bbox": [10, 10, 0, 10]}, "positive area"),
        ({"bbox": "oops"}, r"\[x, y, w, h\]"),
        ({"bbox": [True, 10, 30, 10]}, r"'bbox' must be \[x, y, w, h\], four numbers"),
        ({"bbox": [1, 1, 5, 5, 9]}, r"four numbers"),
        ({"segmentation": [[1, 2, 3, 4, 5, 6]]}, "polygons"),
        ({"segmentation": {"size": [10, 10], "counts": [100]}}, "does not match the image size"),
        ({"segmentation": {"size": [60, 80], "counts": [4800]}}, "empty"),
        ({"bbox": [1, 1, 5, 5], "category_id": "mug"}, "category_id"),
        ({"bbox": [1, 1, 5, 5], "category_id": True}, "category_id"),
        ({"bbox": [1, 1, 5, 5], "score": "high"}, "'score' must be a finite number"),
        ({"bbox": [1, 1, 5, 5], "score": 1e999}, "'score' must be a finite number"),
        ({"bbox": [1e300, 1, 1e300, 3]}, "not inside"),
        ({"bbox": [1, 1, 5, 5], "segmentation": {"size": [60, 80], "counts": [10**12]}}, "sum"),
        ({"bbox": [1, 1, 5, 5], "segmentation": {"size": "x", "counts": "a"}}, "'size'"),
    ],
)
def test_bad_detections_name_the_file_and_entry(tmp_path, entry, message):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([{"bbox": [1, 1, 5, 5]}, entry]))
    with pytest.raises(UserError, match=rf"dets\.json: detection 1.*{message}"):
        read_detections(path, (60, 80))


def test_unreadable_detection_files(tmp_path):
    path = tmp_path / "dets.json"
    path.write_text("{not json")
    with pytest.raises(UserError, match=r"dets\.json.*JSON"):
        read_detections(path, (60, 80))
    path.write_text('{"a": 1}')
    with pytest.raises(UserError, match="list of detections"):
        read_detections(path, (60, 80))
    with pytest.raises(UserError, match="not found"):
        read_detections(tmp_path / "missing.json", (60, 80))


def test_label_masks_split_into_objects(tmp_path):
    labels = np.zeros((30, 40), np.uint8)
    labels[2:5, 3:9] = 7
    labels[10:20, 10:12] = 3
    Image.fromarray(labels).save(tmp_path / "m.png")
    masks = masks_from_label_image(tmp_path / "m.png", (30, 40))
    assert len(masks) == 2
    np.testing.assert_array_equal(masks[0], labels == 3)
    np.testing.assert_array_equal(masks[1], labels == 7)
    Image.fromarray((labels > 0).astype(np.uint8) * 255).save(tmp_path / "binary.png")
    assert len(masks_from_label_image(tmp_path / "binary.png", (30, 40))) == 1
    with pytest.raises(UserError, match="does not match"):
        masks_from_label_image(tmp_path / "m.png", (31, 40))
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(tmp_path / "empty.png")
    with pytest.raises(UserError, match=r"empty\.png.*empty"):
        masks_from_label_image(tmp_path / "empty.png", (30, 40))


def _read_ply(path):
    """An independent reader for the two PLY layouts written (header + ascii or binary body)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    count = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    names = [line.split()[-1] for line in header if line.startswith("property")]
    if "format ascii 1.0" in header:
        rows = np.loadtxt(data[end:].decode("ascii").splitlines(), ndmin=2)
        return rows[:, :3].astype(np.float32), (rows[:, 3:6] if len(names) > 3 else None)
    dtype = [(n, "<f4") for n in names[:3]] + [(n, "u1") for n in names[3:]]
    records = np.frombuffer(data[end:], dtype=dtype, count=count)
    xyz = np.stack([records["x"], records["y"], records["z"]], axis=1)
    rgb = np.stack([records[n] for n in names[3:]], axis=1) if len(names) > 3 else None
    return xyz, rgb


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("with_colors", [False, True])
def test_ply_round_trip(tmp_path, binary, with_colors):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(257, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(257, 3), dtype=np.uint8) if with_colors else None
    path = write_ply(tmp_path / "cloud.ply", points, colors, binary=binary)
    xyz, rgb = _read_ply(path)
    np.testing.assert_array_equal(xyz, points)  # 9 significant digits round-trip float32
    if with_colors:
        np.testing.assert_array_equal(rgb, colors)
    import trimesh

    cloud = trimesh.load(path)  # a third-party reader agrees
    np.testing.assert_allclose(np.asarray(cloud.vertices), points, rtol=1e-6)


def test_nocs_masks_use_255_as_background(tmp_path):
    """NOCS _mask.png files: ids 1..N on a 255 background; CAMERA stores them in R of an RGBA
    image with G = B = 255 on the background. Both give one mask per instance, not one object
    covering the whole image; an explicit background value overrides the guess."""
    labels = np.full((30, 40), 255, np.uint8)
    labels[2:5, 3:9] = 1
    labels[10:20, 10:12] = 4
    Image.fromarray(labels).save(tmp_path / "real_mask.png")
    rgba = np.zeros((30, 40, 4), np.uint8)
    rgba[:, :, 0] = labels
    rgba[:, :, 1] = rgba[:, :, 2] = np.where(labels == 255, 255, 0)
    rgba[:, :, 3] = 255
    Image.fromarray(rgba).save(tmp_path / "camera_mask.png")
    for name in ("real_mask.png", "camera_mask.png"):
        masks = masks_from_label_image(tmp_path / name, (30, 40))
        assert len(masks) == 2, name
        np.testing.assert_array_equal(masks[0], labels == 1)
        np.testing.assert_array_equal(masks[1], labels == 4)
    # Explicit background: with 1 as background, 4 and 255 are the objects.
    masks = masks_from_label_image(tmp_path / "real_mask.png", (30, 40), background=1)
    assert [int(m.sum()) for m in masks] == [20, 30 * 40 - 18 - 20]
    # Neither 0 nor 255 present: the background must be given.
    Image.fromarray(np.where(labels == 255, 7, labels).astype(np.uint8)).save(tmp_path / "odd.png")
    with pytest.raises(UserError, match=r"odd\.png: .*--mask-background"):
        masks_from_label_image(tmp_path / "odd.png", (30, 40))


@pytest.mark.real_data
def test_the_real_nocs_masks_split_into_their_instances():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nocs-samples"
    if not root.is_dir():
        pytest.skip(f"needs the NOCS sample files in {root} (../shared/data beside the repo)")
    for rel, ids in [
        ("Real/train/scene_1/0000_mask.png", [1, 2, 3, 4, 5]),
        ("CAMERA/train/00000/0000_mask.png", [1, 2, 3, 4, 9]),
    ]:
        masks = masks_from_label_image(root / rel, (480, 640))
        assert len(masks) == len(ids), rel
        assert all(0 < m.sum() < 0.1 * m.size for m in masks), rel
