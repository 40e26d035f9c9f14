"""``glissando predict``: every output file, folder mode, and clear errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from glissando import cli
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.predict_io import rle_encode
from glissando.weights import save_pretrained

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
INTRINSICS = ["150", "150", "79.5", "59.5"]
OBJECT_FILES = ("pose.json", "canonical.ply", "camera.ply", "overlay.png")


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    model = GlissandoNet(GlissandoConfig.tiny()).eval()
    folder = tmp_path_factory.mktemp("weights")
    save_pretrained(model, folder, CATEGORIES)
    return folder


def _image() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(120, 160, 3), dtype=np.uint8)


def _labels() -> np.ndarray:
    labels = np.zeros((120, 160), np.uint8)
    labels[20:60, 30:70] = 1
    labels[70:110, 90:150] = 2
    return labels


def _read_ply_xyz(path) -> np.ndarray:
    lines = path.read_text().splitlines()
    start = lines.index("end_header") + 1
    return np.array([[float(v) for v in line.split()[:3]] for line in lines[start:]])


def _check_object_folder(folder) -> dict:
    for name in OBJECT_FILES:
        assert (folder / name).is_file(), f"{folder / name} missing"
    pose = json.loads((folder / "pose.json").read_text())
    assert pose["quaternion_order"] == "xyzw" and len(pose["quaternion"]) == 4
    R, t, s = np.array(pose["R"]), np.array(pose["t"]), pose["s"]
    assert R.shape == (3, 3) and t.shape == (3,) and s > 0
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    canonical = _read_ply_xyz(folder / "canonical.ply")
    camera = _read_ply_xyz(folder / "camera.ply")
    assert canonical.shape == (pose["num_points"], 3)
    np.testing.assert_allclose(camera, s * canonical @ R.T + t, atol=1e-5)
    overlay = np.asarray(Image.open(folder / "overlay.png"))
    assert overlay.shape == (120, 160, 3)
    return pose


def test_mask_input_writes_every_file(weights, tmp_path, capsys):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    Image.fromarray(_labels()).save(tmp_path / "labels.png")
    out = tmp_path / "out"
    args = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--mask", str(tmp_path / "labels.png"), "--out", str(out)]  # fmt: skip
    assert cli.main(args) == 0
    assert "2 object(s)" in capsys.readouterr().out
    poses = [_check_object_folder(out / "scene" / f"object_{k:02d}") for k in range(2)]
    np.testing.assert_allclose(poses[0]["object_box_xyxy"], [29.5, 19.5, 69.5, 59.5])
    assert poses[0]["K"] == [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
    summary = json.loads((out / "scene" / "predictions.json").read_text())
    assert len(summary) == 2 and (out / "scene" / "overlay.png").is_file()
    # The overlay shows something where the object is.
    overlay = np.asarray(Image.open(out / "scene" / "object_00" / "overlay.png"))
    assert (overlay != _image()).any()


def test_boxes_and_binary_ply(weights, tmp_path):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    out = tmp_path / "out"
    args = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--box", "10", "10", "60", "70", "--box", "80", "20", "150", "100",
            "--out", str(out), "--binary-ply"]  # fmt: skip
    assert cli.main(args) == 0
    for k in range(2):
        folder = out / "scene" / f"object_{k:02d}"
        assert all((folder / name).is_file() for name in OBJECT_FILES)
        assert b"binary_little_endian" in (folder / "camera.ply").read_bytes()[:100]


def test_detections_with_rle_and_categories(weights, tmp_path):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    detections = [
        {"bbox": [30, 20, 40, 40], "category_id": 6, "score": 0.9},
        {"segmentation": rle_encode(_labels() == 2), "category_id": 4},
    ]
    (tmp_path / "dets.json").write_text(json.dumps(detections))
    out = tmp_path / "out"
    args = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--detections", str(tmp_path / "dets.json"),
            "--out", str(out)]  # fmt: skip
    assert cli.main(args) == 0
    first = _check_object_folder(out / "scene" / "object_00")
    second = _check_object_folder(out / "scene" / "object_01")
    assert (first["category"], first["category_id"], first["score"]) == ("mug", 6, 0.9)
    assert (second["category"], second["score"]) == ("can", None)
    np.testing.assert_allclose(second["object_box_xyxy"], [89.5, 69.5, 149.5, 109.5])


def test_folder_mode_skips_and_counts_images_without_objects(weights, tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(_image()).save(images / "a.png")
    (images / "a.json").write_text(json.dumps([{"bbox": [10, 10, 50, 50]}]))
    Image.fromarray(_image()[::-1].copy()).save(images / "b.png")
    Image.fromarray(_labels()).save(images / "b_mask.png")
    out = tmp_path / "out"
    args = ["predict", str(weights), "--images", str(images), "--intrinsics", *INTRINSICS,
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert cli.main(args) == 0
    _check_object_folder(out / "a" / "object_00")
    _check_object_folder(out / "b" / "object_01")
    assert not (out / "b_mask").exists()  # masks are not taken for images
    Image.fromarray(_image()).save(images / "c.png")  # no c.json, no c_mask.png
    assert cli.main([*args, "--overwrite"]) == 2
    captured = capsys.readouterr()
    assert "c.png: no c.json or c_mask.png" in captured.err
    assert "2 of 3 image(s)" in captured.out


def test_folder_mode_survives_bad_images_and_detection_entries(weights, tmp_path, capsys):
    """A decompression bomb, a malformed detection entry and a truncated file are each skipped and
    reported; the images after them are still predicted, and the exit code says some failed."""
    images = tmp_path / "images"
    images.mkdir()
    # A 12000 x 12000 PNG of zeros compresses to a few hundred kB: a decompression bomb.
    Image.new("L", (12000, 12000)).save(images / "a_bomb.png")
    (images / "a_bomb.json").write_text(json.dumps([{"bbox": [10, 10, 50, 50]}]))
    Image.fromarray(_image()).save(images / "b_bad_entry.png")
    (images / "b_bad_entry.json").write_text(json.dumps([{"bbox": "wide"}]))
    (images / "c_truncated.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    (images / "c_truncated.json").write_text(json.dumps([{"bbox": [10, 10, 50, 50]}]))
    Image.fromarray(_image()).save(images / "d_good.png")
    (images / "d_good.json").write_text(json.dumps([{"bbox": [10, 10, 50, 50]}]))
    out = tmp_path / "out"
    args = ["predict", str(weights), "--images", str(images), "--intrinsics", *INTRINSICS,
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert cli.main(args) == 2
    captured = capsys.readouterr()
    assert "a_bomb.png: 12000 x 12000 pixels (144 MP) is above the 50 MP limit" in captured.err
    assert "b_bad_entry.json" in captured.err and "c_truncated.png" in captured.err
    assert "Traceback" not in captured.err
    assert "1 of 4 image(s)" in captured.out and "3 image(s) skipped" in captured.err
    _check_object_folder(out / "d_good" / "object_00")
    assert sorted(p.name for p in out.iterdir()) == ["d_good"]  # nothing half-written


def test_a_rerun_never_leaves_stale_objects(weights, tmp_path, capsys):
    """Predicting into a folder that holds an earlier prediction is refused (nothing changes);
    with --overwrite the old object folders are gone, not left beside the new ones."""
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    out = tmp_path / "out"
    base = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--out", str(out)]  # fmt: skip
    two = ["--box", "10", "10", "60", "70", "--box", "80", "20", "150", "100"]
    assert cli.main([*base, *two]) == 0
    before = {p: p.read_bytes() for p in (out / "scene").rglob("*") if p.is_file()}
    capsys.readouterr()
    assert cli.main([*base, "--box", "10", "10", "60", "70"]) == 2
    assert "already holds results of an earlier run; pass --overwrite" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in (out / "scene").rglob("*") if p.is_file()} == before
    assert cli.main([*base, "--box", "10", "10", "60", "70", "--overwrite"]) == 0
    assert sorted(p.name for p in (out / "scene").iterdir() if p.is_dir()) == ["object_00"]
    assert len(json.loads((out / "scene" / "predictions.json").read_text())) == 1
    assert sorted(p.name for p in out.iterdir()) == ["scene"]  # no staging folders left


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_an_output_path_that_cannot_be_a_folder_is_named(weights, tmp_path, capsys, where):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    blocker = tmp_path / "taken.txt"
    blocker.write_text("keep me")
    out = blocker if where == "file" else blocker / "sub"
    args = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--box", "10", "10", "60", "70", "--out", str(out)]  # fmt: skip
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert f"--out: {out} " in err and "is a file" in err
    assert blocker.read_text() == "keep me"


def _run_error(weights, tmp_path, extra, image=None):
    path = tmp_path / "scene.png"
    Image.fromarray(_image() if image is None else image).save(path)
    args = ["predict", str(weights), "--image", str(path), "--out", str(tmp_path / "out"), *extra]
    return cli.main(args)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--intrinsics", "0", "150", "80", "60", "--box", "1", "1", "9", "9"], "focal lengths"),
        (["--intrinsics", "nan", "150", "80", "60", "--box", "1", "1", "9", "9"], "NaN"),
        ([*["--intrinsics", *INTRINSICS], "--box", "100", "10", "200", "50"], "not inside"),
        ([*["--intrinsics", *INTRINSICS], "--box", "10", "10", "5", "50"], "positive area"),
        ([*["--intrinsics", *INTRINSICS]], "needs one of --box, --mask or --detections"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(weights, tmp_path, capsys, extra, message):
    assert _run_error(weights, tmp_path, extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_empty_mask_exits_2(weights, tmp_path, capsys):
    Image.fromarray(np.zeros((120, 160), np.uint8)).save(tmp_path / "empty_mask.png")
    extra = ["--intrinsics", *INTRINSICS, "--mask", str(tmp_path / "empty_mask.png")]
    assert _run_error(weights, tmp_path, extra) == 2
    assert "empty_mask.png: mask is empty" in capsys.readouterr().err
    Image.fromarray(np.ones((50, 50), np.uint8)).save(tmp_path / "small_mask.png")
    extra = ["--intrinsics", *INTRINSICS, "--mask", str(tmp_path / "small_mask.png")]
    assert _run_error(weights, tmp_path, extra) == 2
    assert "does not match the image size" in capsys.readouterr().err


def test_truncated_png_exits_2_from_the_console(weights, tmp_path):
    path = tmp_path / "broken.png"
    Image.fromarray(_image()).save(path)
    path.write_bytes(path.read_bytes()[:3000])
    result = subprocess.run(
        [sys.executable, "-m", "glissando.cli", "predict", str(weights), "--image", str(path),
         "--intrinsics", *INTRINSICS, "--box", "1", "1", "9", "9", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "broken.png: cannot read image" in result.stderr
    assert "Traceback" not in result.stderr


def test_missing_model_exits_2(tmp_path, capsys):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    args = ["predict", str(tmp_path / "nope"), "--image", str(tmp_path / "scene.png"),
            "--intrinsics", *INTRINSICS, "--box", "1", "1", "9", "9",
            "--out", str(tmp_path)]  # fmt: skip
    assert cli.main(args) == 2
    assert "not found" in capsys.readouterr().err


def test_models_that_take_the_category_get_it_from_the_command_line(tmp_path, capsys):
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(
        num_categories=6, category_templates=True, category_input=True
    )
    model = GlissandoNet(config).eval()
    with torch.no_grad():
        model.category_templates.normal_(0.0, 0.2)
    save_pretrained(model, tmp_path / "weights", CATEGORIES)
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    base = ["predict", str(tmp_path / "weights"), "--image", str(tmp_path / "scene.png"),
            "--intrinsics", *INTRINSICS, "--box", "10", "10", "60", "70",
            "--box", "80", "20", "150", "100"]  # fmt: skip
    clouds = {}
    for name, categories in (("names", ["mug", "can"]), ("ids", ["6", "4"]), ("all", ["mug"])):
        out = tmp_path / name
        flags = [f for c in categories for f in ("--category", c)]
        assert cli.main([*base, *flags, "--out", str(out)]) == 0
        clouds[name] = [
            _read_ply_xyz(out / "scene" / f"object_{k:02d}" / "canonical.ply") for k in range(2)
        ]
        pose = json.loads((out / "scene" / "object_00" / "pose.json").read_text())
        assert pose["category"] == "mug"
    np.testing.assert_allclose(clouds["names"][1], clouds["ids"][1])
    np.testing.assert_allclose(clouds["all"][0], clouds["names"][0])
    assert not np.allclose(clouds["all"][1], clouds["names"][1])  # mug vs can template
    capsys.readouterr()
    # No --category: the model's category head names each object, and the outputs say so.
    assert cli.main([*base, "--out", str(tmp_path / "none")]) == 0
    assert "(predicted, p=" in capsys.readouterr().out
    pose = json.loads((tmp_path / "none" / "scene" / "object_00" / "pose.json").read_text())
    assert pose["category_source"] == "predicted" and pose["category"] in CATEGORIES
    assert 0 < pose["category_probability"] <= 1
    flags = ["--category", "mug", "--category", "can", "--category", "bowl"]
    assert cli.main([*base, *flags, "--out", str(tmp_path / "three")]) == 2
    assert "--category: 3 values for 2 objects" in capsys.readouterr().err


def test_mask_inputs_reach_models_trained_on_masked_crops(tmp_path):
    """--mask (and detection masks) are passed on as masks, so a model trained on masked crops
    gets masked crops, as from `Predictor.predict(masks=...)`, without the boxes-only warning."""
    import warnings

    from glissando.predict import Predictor
    from glissando.predict_io import masks_from_label_image

    torch.manual_seed(0)
    model = GlissandoNet(GlissandoConfig.tiny().replace(input_masked=True)).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_pretrained(model, tmp_path / "weights", CATEGORIES)
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    Image.fromarray(_labels()).save(tmp_path / "labels.png")
    rle = rle_encode(_labels() == 2)
    (tmp_path / "dets.json").write_text(json.dumps([{"segmentation": rle, "category_id": 4}]))
    base = ["predict", str(tmp_path / "weights"), "--image", str(tmp_path / "scene.png"),
            "--intrinsics", *INTRINSICS]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the "pass masks" warning would fail the run
        assert (
            cli.main([*base, "--mask", str(tmp_path / "labels.png"), "--out", str(tmp_path / "m")])
            == 0
        )
        assert (
            cli.main(
                [*base, "--detections", str(tmp_path / "dets.json"), "--out", str(tmp_path / "d")]
            )
            == 0
        )
    masks = masks_from_label_image(tmp_path / "labels.png", (120, 160))
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    expected = Predictor.from_pretrained(tmp_path / "weights").predict(_image(), K, masks=masks)
    for k in range(2):
        got = _read_ply_xyz(tmp_path / "m" / "scene" / f"object_{k:02d}" / "canonical.ply")
        np.testing.assert_allclose(got, expected[k].points_canonical, atol=1e-5)
    from_detection = _read_ply_xyz(tmp_path / "d" / "scene" / "object_00" / "canonical.ply")
    np.testing.assert_allclose(from_detection, expected[1].points_canonical, atol=1e-5)
    boxes_only = Predictor.from_pretrained(tmp_path / "weights")
    with pytest.warns(UserWarning, match="masked crops"):
        unmasked = boxes_only.predict(_image(), K, boxes=[expected[1].object_box], box_mask="none")
    assert not np.allclose(unmasked[0].points_canonical, expected[1].points_canonical, atol=1e-5)


def test_an_onnx_model_runs_without_naming_the_backend(weights, tmp_path, capsys):
    """docs/inference.md runs `glissando predict model.onnx ...` with no --backend; --backend torch
    on an ONNX file is the one refused combination."""
    pytest.importorskip("onnxruntime", reason="needs the [export] extra")
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    onnx_file = tmp_path / "model.onnx"
    assert cli.main(["export", str(weights), "--format", "onnx", "--out", str(onnx_file)]) == 0
    base = ["predict", str(onnx_file), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--box", "10", "10", "60", "70"]  # fmt: skip
    assert cli.main([*base, "--out", str(tmp_path / "a")]) == 0
    torch_out = tmp_path / "b"
    torch_args = ["predict", str(weights), *base[2:], "--out", str(torch_out)]
    assert cli.main(torch_args) == 0
    a = _read_ply_xyz(tmp_path / "a" / "scene" / "object_00" / "canonical.ply")
    b = _read_ply_xyz(torch_out / "scene" / "object_00" / "canonical.ply")
    np.testing.assert_allclose(a, b, atol=1e-4)
    capsys.readouterr()
    assert cli.main([*base, "--backend", "torch", "--out", str(tmp_path / "c")]) == 2
    assert "onnxruntime" in capsys.readouterr().err


def test_nocs_mask_and_mask_background_from_the_command_line(weights, tmp_path, capsys):
    Image.fromarray(_image()).save(tmp_path / "scene.png")
    labels = np.where(_labels() == 0, 255, _labels()).astype(np.uint8)  # NOCS: 255 = background
    Image.fromarray(labels).save(tmp_path / "scene_mask.png")
    base = ["predict", str(weights), "--image", str(tmp_path / "scene.png"), "--intrinsics",
            *INTRINSICS, "--mask", str(tmp_path / "scene_mask.png")]  # fmt: skip
    assert cli.main([*base, "--out", str(tmp_path / "a")]) == 0
    assert "2 object(s)" in capsys.readouterr().out
    assert cli.main([*base, "--out", str(tmp_path / "b"), "--mask-background", "1"]) == 0
    assert "2 object(s)" in capsys.readouterr().out  # 2 and 255
    with pytest.raises(SystemExit):
        cli.main([*base, "--out", str(tmp_path / "c"), "--mask-background", "-3"])
    assert "--mask-background: expected a label value 0..65535" in capsys.readouterr().err
