"""Unit tests of the data layer's decoders, schema/collation, TFRecord/Example and PnP."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch
from PIL import Image

from glissando.data import io as dio
from glissando.data.pnp import pnp_dlt, project, solve_pnp
from glissando.data.schema import (
    BadSample,
    SampleError,
    SkipBadSamples,
    collate,
    skip_bad_collate,
)
from glissando.data.tfrecord import (
    RecordError,
    crc32c,
    crc32c_naive,
    iter_tfrecord,
    make_example,
    masked_crc32c,
    parse_example,
    write_tfrecord,
)


def test_depth_decoding_both_forms(tmp_path):
    mm = np.array([[0, 1, 255], [256, 1234, 32001]], dtype=np.int64)
    three = np.stack([mm % 256, mm // 256, np.full_like(mm, 7)], -1).astype(np.uint8)
    Image.fromarray(three).save(tmp_path / "d3.png")
    Image.fromarray(mm.clip(0, 65535).astype(np.uint16)).save(tmp_path / "d16.png")
    got3 = dio.read_depth(tmp_path / "d3.png")
    expected = mm.astype(np.float32) / 1000
    expected[1, 2] = 0.0  # 32001 = no depth in the 3-channel CAMERA form
    np.testing.assert_allclose(got3, expected, rtol=0, atol=1e-7)
    got16 = dio.read_depth(tmp_path / "d16.png")
    np.testing.assert_allclose(got16, mm.astype(np.float32) / 1000, atol=1e-7)


def test_coord_z_flip_and_mask_channel(tmp_path):
    png = np.zeros((2, 2, 4), np.uint8)
    png[0, 0] = [255, 0, 51, 255]
    Image.fromarray(png).save(tmp_path / "c.png")
    coord = dio.read_coord(tmp_path / "c.png")
    np.testing.assert_allclose(coord[0, 0], [1.0, 0.0, 1 - 51 / 255], atol=1e-7)
    mask = np.full((2, 3, 4), 255, np.uint8)
    mask[1, 2, :3] = [4, 0, 0]
    Image.fromarray(mask).save(tmp_path / "m.png")
    got = dio.read_mask(tmp_path / "m.png")
    assert got.shape == (2, 3) and got[1, 2] == 4 and (got == 255).sum() == 5


def test_bad_files_raise_sample_error_naming_the_file(tmp_path):
    with pytest.raises(SampleError, match="missing.png"):
        dio.read_color(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    with pytest.raises(SampleError, match="junk.png"):
        dio.read_mask(tmp_path / "junk.png")
    (tmp_path / "m_meta.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(SampleError, match="m_meta.txt:1"):
        dio.parse_meta(tmp_path / "m_meta.txt")
    (tmp_path / "ok_meta.txt").write_text("1 0 02954340 abc\n2 6 mug2_scene3_norm\n\n")
    assert dio.parse_meta(tmp_path / "ok_meta.txt") == [
        (1, 0, "02954340/abc"),
        (2, 6, "mug2_scene3_norm"),
    ]


def _sample(n_points=5, label="a"):
    return {
        "image": torch.rand(3, 4, 4),
        "points": np.random.rand(n_points, 3).astype(np.float32),
        "category": label,
        "category_id": 2,
        "symmetric": True,
        "hierarchy": {"fps": [np.arange(3)], "group": [np.zeros((3, 2), np.int64)]},
    }


def test_collate_stacks_tensors_and_keeps_strings():
    batch = collate([_sample(label="a"), _sample(label="b")])
    assert batch["image"].shape == (2, 3, 4, 4)
    assert batch["points"].shape == (2, 5, 3) and batch["points"].dtype == torch.float32
    assert batch["category"] == ["a", "b"]
    assert batch["category_id"].tolist() == [2, 2] and batch["symmetric"].dtype == torch.bool
    assert batch["hierarchy"]["fps"][0].shape == (2, 3)
    assert batch["hierarchy"]["group"][0].shape == (2, 3, 2)
    with pytest.raises(ValueError, match="keys"):
        collate([_sample(), {"image": torch.rand(3, 4, 4)}])


class _Flaky:
    def __len__(self):
        return 6

    def __getitem__(self, i):
        if i % 3 == 1:
            raise SampleError(f"file{i}.png: cannot decode")
        return _sample(label=str(i))


def test_skip_bad_samples_through_a_dataloader_with_workers():
    loader = torch.utils.data.DataLoader(
        SkipBadSamples(_Flaky()), batch_size=3, collate_fn=skip_bad_collate, num_workers=2
    )
    batches = list(loader)
    assert [b["category"] for b in batches] == [["0", "2"], ["3", "5"]]
    assert [len(b["skipped"]) for b in batches] == [1, 1]
    assert "file1.png" in batches[0]["skipped"][0]
    assert skip_bad_collate([BadSample(0, "x"), None]) is None


def test_crc32c_matches_bitwise_reference_and_check_value():
    assert crc32c(b"123456789") == 0xE3069283  # the published CRC-32C check value
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 8, 9, 63, 1000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == crc32c_naive(data)
    crc = crc32c(b"abc")
    rotated = ((crc >> 15) | (crc << 17)) & 0xFFFFFFFF
    assert masked_crc32c(b"abc") == (rotated + 0xA282EAD8) % 2**32


def test_example_wire_format_is_tensorflows():
    # Hand-encoded protobuf: Example{features{feature{"a": Feature{int64_list{value: [1, 2]}}}}}
    int64_list = bytes([0x0A, 2, 1, 2])  # field 1, packed
    feature = bytes([0x1A, len(int64_list)]) + int64_list  # oneof field 3
    entry = bytes([0x0A, 1]) + b"a" + bytes([0x12, len(feature)]) + feature
    features = bytes([0x0A, len(entry)]) + entry
    example = bytes([0x0A, len(features)]) + features
    assert make_example({"a": np.array([1, 2])}) == example
    parsed = parse_example(example)
    assert parsed["a"].tolist() == [1, 2]
    both = parse_example(make_example({"f": [0.5, -2.0], "b": [b"x", b"yz"]}))
    assert both["f"].tolist() == [0.5, -2.0] and both["b"] == [b"x", b"yz"]


def test_tfrecord_roundtrip_and_corruption(tmp_path):
    path = tmp_path / "r.tfrecord"
    assert write_tfrecord(path, [b"hello", b"", b"world" * 100]) == 3
    records = [data for _, data in iter_tfrecord(path)]
    assert records == [b"hello", b"", b"world" * 100]
    raw = bytearray(path.read_bytes())
    (length,) = struct.unpack("<Q", raw[:8])
    assert length == 5
    raw[12] ^= 0xFF  # flip a data byte of the first record
    (tmp_path / "bad.tfrecord").write_bytes(bytes(raw))
    with pytest.raises(RecordError, match="CRC mismatch"):
        list(iter_tfrecord(tmp_path / "bad.tfrecord"))
    (tmp_path / "short.tfrecord").write_bytes(path.read_bytes()[:-3])
    with pytest.raises(RecordError, match="truncated"):
        list(iter_tfrecord(tmp_path / "short.tfrecord"))


@pytest.mark.parametrize("n", [6, 40, 500])
def test_pnp_recovers_pose(n):
    from glissando.data.fixtures import random_rotation

    rng = np.random.default_rng(n)
    K = np.array([[600.0, 0, 320], [0, 590, 240], [0, 0, 1]])
    R, t = random_rotation(rng), np.array([0.05, -0.02, 0.8])
    X = rng.uniform(-0.1, 0.1, (n, 3))
    uv = project(X, K, R, t)
    R_dlt, t_dlt = pnp_dlt(X, uv, K)  # exact data: the linear solution is exact
    np.testing.assert_allclose(R_dlt, R, atol=1e-6)
    np.testing.assert_allclose(t_dlt, t, atol=1e-6)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    if n >= 40:  # gross outliers on 10% of the points: the robust refinement ignores them
        bad = rng.choice(n, n // 10, replace=False)
        noisy[bad] += rng.uniform(30, 60, (len(bad), 2))
    R_fit, t_fit, median_px = solve_pnp(X, noisy, K)
    angle = np.degrees(np.arccos(np.clip((np.trace(R_fit @ R.T) - 1) / 2, -1, 1)))
    assert angle < (3.0 if n == 6 else 0.5)
    assert np.linalg.norm(t_fit - t) < (0.02 if n == 6 else 0.003)
    assert median_px < 1.0
