"""A user's photo with no more than a box: intrinsics from EXIF or a field-of-view guess
(glissando.predict_camera), a GrabCut mask from the box (glissando.predict_masks), the category
from the model's head, and warnings as one line each (``glissando predict``)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from glissando import cli
from glissando.errors import UserError
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.predict_camera import (
    DEFAULT_FOV_DEG,
    FULL_FRAME_DIAGONAL_MM,
    exif_intrinsics,
    fov_intrinsics,
    photo_intrinsics,
)
from glissando.predict_masks import box_mask, grabcut_mask
from glissando.weights import save_pretrained

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
WIDTH, HEIGHT = 320, 240
#: The disc the photos show, and the box a user would draw around it (pixel edges, loose).
DISC_CENTRE, DISC_RADIUS = (160, 120), 50
BOX = ["100", "60", "220", "180"]


def _photo() -> np.ndarray:
    """A red disc on a dull textured background, ``(HEIGHT, WIDTH, 3)`` uint8."""
    rng = np.random.default_rng(0)
    image = (rng.random((HEIGHT, WIDTH, 3)) * 60 + 40).astype(np.uint8)
    image[_disc()] = [220, 60, 40]
    return image


def _disc() -> np.ndarray:
    rows, cols = np.mgrid[:HEIGHT, :WIDTH]
    return (cols - DISC_CENTRE[0]) ** 2 + (rows - DISC_CENTRE[1]) ** 2 < DISC_RADIUS**2


def _jpeg(path, main_tags=None, exif_ifd_tags=None):
    """A JPEG of `_photo` with the given tags in the main IFD and in the Exif sub-IFD."""
    exif = Image.Exif()
    for tag, value in (main_tags or {}).items():
        exif[tag] = value
    if exif_ifd_tags:
        sub = exif.get_ifd(0x8769)
        sub.update(exif_ifd_tags)
    Image.fromarray(_photo()).save(path, exif=exif, quality=95)
    return path


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A model like the demo's: trained on masked crops, with the category head and the category
    as input (so a box alone needs a mask and a category)."""
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(
        input_masked=True, num_categories=6, category_input=True, category_templates=True
    )
    model = GlissandoNet(config).eval()
    folder = tmp_path_factory.mktemp("weights")
    save_pretrained(model, folder, CATEGORIES)
    return folder


# ------------------------------------------------------------------------------------------------
# intrinsics


def test_focal_length_in_35mm_film_gives_the_focal_by_the_diagonal(tmp_path):
    path = _jpeg(tmp_path / "phone.jpg", {0xA405: 26})
    camera = photo_intrinsics(path)
    focal = 26 * math.hypot(WIDTH, HEIGHT) / FULL_FRAME_DIAGONAL_MM
    np.testing.assert_allclose(camera.K[0, 0], focal)
    np.testing.assert_allclose(camera.K[1, 1], focal)
    np.testing.assert_allclose(camera.K[:2, 2], [(WIDTH - 1) / 2, (HEIGHT - 1) / 2])
    assert camera.source == "exif: FocalLengthIn35mmFilm 26 mm"


def test_focal_length_with_the_focal_plane_resolution(tmp_path):
    # 4.2 mm lens, 1000 pixels per cm on the sensor, tags written for a photo twice as wide.
    tags = {0x920A: 4.2, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 2 * WIDTH}
    camera = photo_intrinsics(_jpeg(tmp_path / "camera.jpg", exif_ifd_tags=tags))
    np.testing.assert_allclose(camera.K[0, 0], 4.2 * 1000.0 / 10.0 / 2)
    assert camera.source.startswith("exif: FocalLength 4.2 mm, FocalPlaneXResolution")


def test_the_35mm_equivalent_wins_and_the_sub_ifd_is_read(tmp_path):
    tags = {0xA405: 52, 0x920A: 4.2, 0xA20E: 1000.0, 0xA210: 3}
    camera = photo_intrinsics(_jpeg(tmp_path / "both.jpg", exif_ifd_tags=tags))
    assert camera.source == "exif: FocalLengthIn35mmFilm 52 mm"


@pytest.mark.parametrize(
    ("main_tags", "reason"),
    [
        ({}, "no EXIF"),
        ({0x920A: 4.2}, "FocalLength 4.2 mm without the sensor size"),
        ({0xA405: 0}, "no EXIF focal length"),  # 0 = unknown
        ({0xA405: 1}, "implausible"),  # 1 mm equivalent: a 174 degree view
    ],
)
def test_without_usable_exif_the_field_of_view_guess_says_why(tmp_path, main_tags, reason):
    path = _jpeg(tmp_path / "photo.jpg", main_tags)
    with pytest.warns(UserWarning, match="60 deg horizontal field of view"):
        camera = photo_intrinsics(path)
    expected = fov_intrinsics(WIDTH, HEIGHT, DEFAULT_FOV_DEG)
    np.testing.assert_allclose(camera.K, expected.K)
    np.testing.assert_allclose(camera.K[0, 0], (WIDTH / 2) / math.tan(math.radians(30)))
    assert camera.source.startswith("guess: 60 deg horizontal FOV (") and reason in camera.source


def test_a_stated_field_of_view_wins_over_exif(tmp_path):
    path = _jpeg(tmp_path / "phone.jpg", {0xA405: 26})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        camera = photo_intrinsics(path, fov_deg=90.0)
    np.testing.assert_allclose(camera.K[0, 0], WIDTH / 2)
    assert camera.source == "guess: 90 deg horizontal FOV"
    for bad in (0.0, 180.0, float("nan"), True):
        with pytest.raises(UserError, match="fov_deg: expected a horizontal field of view"):
            fov_intrinsics(WIDTH, HEIGHT, bad)


def test_exif_of_other_kinds_is_ignored():
    found, why = exif_intrinsics(None, WIDTH, HEIGHT)
    assert found is None and why == "no EXIF"
    exif = Image.Exif()
    exif[0xA405] = "twenty-six"  # a string where a number belongs
    assert exif_intrinsics(exif, WIDTH, HEIGHT)[0] is None


def test_a_turned_photo_is_used_as_stored_with_a_warning(tmp_path):
    from glissando.predict_inputs import load_image

    path = _jpeg(tmp_path / "portrait.jpg", {0x0112: 6})
    with pytest.warns(UserWarning, match="EXIF orientation 6 .*rotated 90 deg clockwise.* 320x240"):
        pixels = load_image(path)
    assert pixels.shape == (HEIGHT, WIDTH, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_image(_jpeg(tmp_path / "upright.jpg", {0x0112: 1}))


# ------------------------------------------------------------------------------------------------
# masks from boxes


def test_grabcut_finds_the_object_in_a_loose_box():
    image = _photo().astype(np.float32) / 255.0
    box = [float(v) for v in BOX]
    mask = grabcut_mask(image, box)
    disc = _disc()
    assert (mask & disc).sum() / (mask | disc).sum() > 0.95
    assert not mask[:, :100].any() and not mask[:60].any()  # nothing outside the box
    np.testing.assert_array_equal(mask, grabcut_mask(image, box))  # seeded: deterministic
    assert box_mask(image, box, "none") is None
    with pytest.raises(UserError, match="box_mask: expected one of grabcut, none"):
        box_mask(image, box, "magic")


def test_grabcut_on_a_box_over_the_whole_image_and_on_a_tiny_box():
    image = _photo().astype(np.float32) / 255.0
    whole = grabcut_mask(image, [-0.5, -0.5, WIDTH - 0.5, HEIGHT - 0.5])
    disc = _disc()
    assert (whole & disc).sum() / (whole | disc).sum() > 0.9
    tiny = grabcut_mask(image, [159.5, 119.5, 160.5, 120.5])  # one pixel: the box is the mask
    assert tiny.sum() == 1 and tiny[120, 160]


# ------------------------------------------------------------------------------------------------
# the command line


def _predict(weights, image, out, *extra):
    return cli.main(["predict", str(weights), "--image", str(image), "--out", str(out), *extra])


def test_a_photo_with_only_a_box_gets_mask_intrinsics_and_category(weights, tmp_path, capsys):
    """The issue's done-when: no mask, no intrinsics, no category; every output names where the
    mask, the intrinsics and the category came from."""
    photo = _jpeg(tmp_path / "photo.jpg", {0xA405: 26})
    out = tmp_path / "out"
    assert _predict(weights, photo, out, "--box", *BOX, "--html") == 0
    captured = capsys.readouterr()
    assert "exif: FocalLengthIn35mmFilm 26 mm" in captured.out
    assert "(predicted, p=" in captured.out and "mask by grabcut from the box" in captured.out
    assert captured.err == ""  # EXIF intrinsics: nothing to warn about
    folder = out / "photo" / "object_00"
    pose = json.loads((folder / "pose.json").read_text())
    assert pose["K_source"] == "exif: FocalLengthIn35mmFilm 26 mm"
    assert pose["mask_source"] == "grabcut"
    assert pose["category_source"] == "predicted" and pose["category"] in CATEGORIES
    assert pose["category_id"] == CATEGORIES.index(pose["category"]) + 1
    assert 1 / 6 <= pose["category_probability"] <= 1
    mask = np.asarray(Image.open(folder / "mask.png")) > 0
    assert (mask & _disc()).sum() / (mask | _disc()).sum() > 0.9
    # The mask's tight box, not the loose one drawn, sets the crop (as a given mask does).
    np.testing.assert_allclose(pose["object_box_xyxy"], [109.5, 69.5, 209.5, 169.5], atol=2)
    page = (out / "photo" / "page.html").read_text()
    assert "exif: FocalLengthIn35mmFilm 26 mm" in page and "predicted (p = " in page


def test_a_photo_without_exif_gets_the_stated_guess_and_one_warning_line(weights, tmp_path, capsys):
    photo = tmp_path / "plain.png"
    Image.fromarray(_photo()).save(photo)
    assert _predict(weights, photo, tmp_path / "out", "--box", *BOX, "--category", "bowl") == 0
    captured = capsys.readouterr()
    assert "guess: 60 deg horizontal FOV (no EXIF)" in captured.out
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("glissando predict: warning: ")
    assert "plain.png: no EXIF" in lines[0]
    assert "UserWarning" not in captured.err and ".py" not in captured.err
    pose = json.loads((tmp_path / "out" / "plain" / "object_00" / "pose.json").read_text())
    assert pose["K_source"] == "guess: 60 deg horizontal FOV (no EXIF)"
    assert (pose["category"], pose["category_source"]) == ("bowl", "given")
    assert pose["category_probability"] is None
    # --quiet: the same run, no warning; --fov-deg: the stated guess, no warning either.
    extra = ["--box", *BOX, "--overwrite"]
    assert _predict(weights, photo, tmp_path / "out", *extra, "--quiet") == 0
    assert capsys.readouterr().err == ""
    assert _predict(weights, photo, tmp_path / "out", *extra, "--fov-deg", "70") == 0
    captured = capsys.readouterr()
    assert "guess: 70 deg horizontal FOV" in captured.out and captured.err == ""


def test_box_mask_none_keeps_the_background_with_a_one_line_warning(weights, tmp_path, capsys):
    photo = _jpeg(tmp_path / "photo.jpg", {0xA405: 26})
    assert _predict(weights, photo, tmp_path / "out", "--box", *BOX, "--box-mask", "none") == 0
    captured = capsys.readouterr()
    assert "no mask (box crop)" in captured.out
    assert captured.err.count("\n") == 1 and "warning: predict: this model was trained" in (
        captured.err
    )
    folder = tmp_path / "out" / "photo" / "object_00"
    assert json.loads((folder / "pose.json").read_text())["mask_source"] == "none"
    assert not (folder / "mask.png").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--box", *BOX, "--category", "spoon"], "--category: 'spoon' is not one of this model's"),
        (["--box", *BOX, "--category", "7"], "--category: id 7 is not one of this model's 1..6"),
        (["--box", "200", "10", "400", "50"], "is not inside the 320x240 image"),
        (["--box", *BOX, "--fov-deg", "0"], "--fov-deg: expected a horizontal field of view"),
    ],
)
def test_bad_photo_arguments_exit_2_with_one_line(weights, tmp_path, capsys, extra, message):
    photo = _jpeg(tmp_path / "photo.jpg", {0xA405: 26})
    assert _predict(weights, photo, tmp_path / "out", *extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out" / "photo").exists()
    # --fov-deg and --intrinsics exclude each other (argparse's usage error, exit 2).
    with pytest.raises(SystemExit) as exit_info:
        _predict(weights, photo, tmp_path / "out", *extra, "--fov-deg", "60",
                 "--intrinsics", "100", "100", "50", "50")  # fmt: skip
    assert exit_info.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_onnx_models_predict_the_category_and_older_exports_ask_for_it(weights, tmp_path, capsys):
    """The exported graph carries the category head's logits: the ONNX backend names the category
    as the torch one does. A graph without that output (exported before it existed) cannot: the
    error names --category."""
    pytest.importorskip("onnxruntime", reason="needs the [export] extra")
    import onnx

    from glissando.export import CATEGORY_LOGITS_OUTPUT, export_onnx
    from glissando.weights import load_model

    model, meta = load_model(weights)
    data = export_onnx(model, tmp_path / "model.onnx", meta=meta)
    photo = _jpeg(tmp_path / "photo.jpg", {0xA405: 26})
    for name, model_path in (("torch", weights), ("onnx", tmp_path / "model.onnx")):
        assert _predict(model_path, photo, tmp_path / name, "--box", *BOX) == 0
    poses = [
        json.loads((tmp_path / name / "photo" / "object_00" / "pose.json").read_text())
        for name in ("torch", "onnx")
    ]
    assert poses[1]["category_source"] == "predicted"
    assert poses[0]["category"] == poses[1]["category"]
    assert poses[1]["category_probability"] == pytest.approx(poses[0]["category_probability"])
    proto = onnx.load_from_string(data)
    (logits,) = [o for o in proto.graph.output if o.name == CATEGORY_LOGITS_OUTPUT]
    proto.graph.output.remove(logits)
    (tmp_path / "older.onnx").write_bytes(proto.SerializeToString())
    capsys.readouterr()
    assert _predict(tmp_path / "older.onnx", photo, tmp_path / "old", "--box", *BOX) == 2
    err = capsys.readouterr().err
    assert "give --category NAME (one of bottle, bowl" in err and "Traceback" not in err
    extra = ["--box", *BOX, "--category", "mug"]
    assert _predict(tmp_path / "older.onnx", photo, tmp_path / "old", *extra) == 0


def test_warning_lines_fold_newlines():
    assert cli.warning_line("predict", "a\nb  c") == "glissando predict: warning: a b c"
