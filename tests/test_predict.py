"""Predictor: crops, batching, input checks and results (glissando.predict)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from _tiny_model import perturbed_tiny_model
from glissando import geometry
from glissando.errors import UserError
from glissando.model import GlissandoNet
from glissando.predict import ObjectPrediction, Predictor
from glissando.predict_inputs import check_intrinsics, load_image, model_crop_box
from glissando.weights import save_pretrained

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
K_FULL = np.array([[220.0, 0.0, 97.0], [0.0, 230.0, 71.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def model() -> GlissandoNet:
    return perturbed_tiny_model()


@pytest.fixture(scope="module")
def predictor(model) -> Predictor:
    from glissando.weights import weights_config

    return Predictor(model, weights_config(model.config, CATEGORIES), batch_size=16)


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    # Smooth random colours (like a photo, unlike white noise every crop differs in content).
    noise = np.random.default_rng(0).uniform(0, 1, size=(150, 200, 3))
    smooth = gaussian_filter(noise, (6, 6, 0))
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return np.round(255 * smooth).astype(np.uint8)


def _forward(model, crop_hwc: np.ndarray, K_crop: np.ndarray):
    with torch.inference_mode():
        return model(
            torch.from_numpy(np.ascontiguousarray(crop_hwc.transpose(2, 0, 1)))[None].float(),
            torch.from_numpy(K_crop)[None].float(),
        )


def test_predict_matches_an_independent_crop_and_forward(model, predictor, image):
    box = np.array([40.5, 30.5, 90.5, 100.5])
    (result,) = predictor.predict(image, K_FULL, boxes=box)
    assert isinstance(result, ObjectPrediction)
    # Independent path: the square box by hand, the full-image crop of geometry, one forward.
    side = max(box[2] - box[0], box[3] - box[1]) * 1.1
    centre = (box[:2] + box[2:]) / 2
    crop_box = np.concatenate([centre - side / 2, centre + side / 2])
    np.testing.assert_allclose(result.crop_box, crop_box, atol=1e-9)
    crop = geometry.crop_and_resize(image.astype(np.float32) / 255.0, crop_box, (32, 32))
    np.testing.assert_allclose(result.crop, crop, atol=1e-6)
    K_crop = geometry.crop_intrinsics(K_FULL, crop_box, (32, 32))
    np.testing.assert_allclose(result.K_crop, K_crop, atol=1e-9)
    out = _forward(model, crop, K_crop)
    np.testing.assert_allclose(result.points_canonical, out.points[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(result.t, out.translation[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(result.s, float(out.scale[0]), rtol=1e-5)
    np.testing.assert_allclose(result.quaternion, out.quaternion[0].numpy(), atol=1e-5)
    # Posed points, rotation and quaternion agree with each other.
    R = geometry.quaternion_to_matrix(torch.from_numpy(result.quaternion)).numpy()
    np.testing.assert_allclose(result.R, R, atol=1e-5)
    expected = result.s * result.points_canonical @ result.R.T + result.t
    np.testing.assert_allclose(result.points_camera, expected, atol=1e-5)
    assert abs(np.linalg.norm(result.quaternion) - 1) < 1e-5


@pytest.mark.parametrize(("ox", "oy"), [(17, 9), (30, 0), (5, 21)])
def test_prediction_on_a_crop_with_shifted_intrinsics_agrees(predictor, image, ox, oy):
    """Cropping the image at an integer offset and shifting (cx, cy) by it samples exactly the same
    pixels, so every output agrees to float precision."""
    boxes = np.array([[60.5, 45.5, 110.5, 95.5], [80.0, 50.0, 121.0, 103.0]])
    full = predictor.predict(image, K_FULL, boxes=boxes)
    sub_image = image[oy : oy + 130, ox : ox + 150]
    K_sub = K_FULL.copy()
    K_sub[0, 2] -= ox
    K_sub[1, 2] -= oy
    shifted = boxes - np.array([ox, oy, ox, oy])
    sub = predictor.predict(sub_image, K_sub, boxes=shifted)
    for a, b in zip(full, sub):
        # The square crops lie inside both images (so zero padding plays no part).
        assert a.crop_box[0] >= -0.5 and a.crop_box[1] >= -0.5
        assert b.crop_box[2] <= sub_image.shape[1] - 0.5 and b.crop_box[3] <= sub_image.shape[0]
        np.testing.assert_allclose(a.crop_box - [ox, oy, ox, oy], b.crop_box, atol=1e-9)
        np.testing.assert_allclose(a.K_crop, b.K_crop, atol=1e-9)
        np.testing.assert_array_equal(a.crop, b.crop)
        for field in ("points_canonical", "R", "quaternion", "t", "points_camera"):
            np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-6)
        assert a.s == pytest.approx(b.s, rel=1e-6)
    # The test can fail: a wrong principal point changes the translation.
    off = predictor.predict(sub_image, K_FULL, boxes=shifted)
    assert np.abs(off[0].t - full[0].t).max() > 1e-3


def test_masks_give_the_same_crop_as_their_boxes(predictor, image):
    masks = np.zeros((2, 150, 200), dtype=bool)
    masks[0, 30:80, 50:70] = True
    masks[1, 100:140, 120:190] = True
    by_mask = predictor.predict(image, K_FULL, masks=masks)
    boxes = [[49.5, 29.5, 69.5, 79.5], [119.5, 99.5, 189.5, 139.5]]
    by_box = predictor.predict(image, K_FULL, boxes=boxes)
    for a, b in zip(by_mask, by_box):
        np.testing.assert_array_equal(a.object_box, b.object_box)
        np.testing.assert_allclose(a.t, b.t, atol=1e-7)


@pytest.mark.parametrize("batch_size", [1, 3, 16])
def test_batching_does_not_change_results(model, image, batch_size):
    rng = np.random.default_rng(batch_size)
    corners = rng.uniform([0, 0], [140, 100], size=(7, 2))
    sizes = rng.uniform(15, 50, size=(7, 1))
    boxes = np.concatenate([corners, corners + sizes], axis=1)
    reference = Predictor(model, batch_size=7).predict(image, K_FULL, boxes=boxes)
    batched = Predictor(model, batch_size=batch_size).predict(image, K_FULL, boxes=boxes)
    assert [r.index for r in batched] == list(range(7))
    # float32 kernels round differently per batch size (~1e-5 here).
    for a, b in zip(reference, batched):
        np.testing.assert_allclose(a.points_canonical, b.points_canonical, atol=1e-4)
        np.testing.assert_allclose(a.t, b.t, atol=1e-4)
    mixed_up = np.abs(reference[0].points_canonical - batched[1].points_canonical).max()
    assert mixed_up > 1e-3, mixed_up


def test_non_square_models_use_the_input_aspect():
    box = model_crop_box(np.array([10.0, 20.0, 30.0, 80.0]), 0.1, (192, 256))
    width, height = box[2] - box[0], box[3] - box[1]
    assert width / height == pytest.approx(256 / 192)
    assert box[0] <= 10 and box[1] <= 20 and box[2] >= 30 and box[3] >= 80
    np.testing.assert_allclose((box[:2] + box[2:]) / 2, [20.0, 50.0])


def test_image_sources_agree(predictor, image, tmp_path):
    path = tmp_path / "image.png"
    Image.fromarray(image).save(path)
    box = [30.0, 20.0, 100.0, 90.0]
    reference = predictor.predict(image, K_FULL, boxes=box)[0].t
    sources = [
        str(path),
        path,
        Image.open(path),
        image.astype(np.float32) / 255.0,
        torch.from_numpy(image.transpose(2, 0, 1).astype(np.float32) / 255.0),
    ]
    for source in sources:
        t = predictor.predict(source, K_FULL, boxes=box)[0].t
        np.testing.assert_allclose(t, reference, atol=1e-6)  # x / 255 vs x * (1 / 255)


def test_rgba_and_greyscale_are_converted_with_a_warning(tmp_path, image):
    rgba = np.concatenate([image, np.full(image.shape[:2] + (1,), 7, np.uint8)], axis=2)
    with pytest.warns(UserWarning, match="alpha"):
        np.testing.assert_allclose(load_image(rgba), image / 255.0, atol=1e-7)
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    with pytest.warns(UserWarning, match="alpha"):
        np.testing.assert_allclose(load_image(tmp_path / "rgba.png"), image / 255.0, atol=1e-7)
    grey = image[:, :, 0]
    with pytest.warns(UserWarning, match="greyscale"):
        converted = load_image(grey)
    np.testing.assert_allclose(converted, np.repeat(grey[:, :, None], 3, axis=2) / 255.0)
    Image.fromarray(grey).save(tmp_path / "grey.png")
    with pytest.warns(UserWarning, match="greyscale"):
        assert load_image(tmp_path / "grey.png").shape == image.shape
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_image(image)  # RGB: no warning


def test_truncated_png_names_the_file(tmp_path, image, predictor):
    path = tmp_path / "broken.png"
    Image.fromarray(image).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match=r"broken\.png.*cannot read image"):
        predictor.predict(path, K_FULL, boxes=[0, 0, 10, 10])
    with pytest.raises(UserError, match="not found"):
        load_image(tmp_path / "missing.png")
    with pytest.raises(UserError, match=r"\[0, 1\]"):
        load_image(image.astype(np.float32))  # 0..255 floats


@pytest.mark.parametrize(
    ("K", "message"),
    [
        (np.eye(2), "3x3 matrix or"),
        ([100.0, 100.0, 50.0], "3x3 matrix or"),
        ([100.0, np.nan, 50.0, 40.0], "NaN"),
        ([100.0, -100.0, 50.0, 40.0], "focal lengths must be positive"),
        ([0.0, 100.0, 50.0, 40.0], "focal lengths must be positive"),
        ([[100.0, 0, 50], [0, 100, 40], [0, 0, 2]], "pinhole"),
        ("abc", "numbers"),
        ([1e-30, 1e-30, 50.0, 40.0], "outside 1..1e[+]06 pixels"),
        ([0.5, 100.0, 50.0, 40.0], "outside"),
        ([2e6, 2e6, 50.0, 40.0], "outside"),
        ([100.0, 500.0, 50.0, 40.0], "pixel aspect"),
        ([100.0, 100.0, 5e7, 40.0], "principal point"),
    ],
)
def test_malformed_intrinsics_are_rejected(K, message):
    with pytest.raises(UserError, match=message):
        check_intrinsics(K)


def test_four_intrinsics_equal_the_matrix():
    np.testing.assert_array_equal(check_intrinsics([220.0, 230.0, 97.0, 71.0]), K_FULL)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"masks": np.zeros((150, 200), bool)}, "empty"),
        ({"masks": np.ones((100, 200), bool)}, "does not match the image size"),
        ({"masks": np.ones((2, 150, 200), bool), "boxes": [0, 0, 5, 5]}, "not both"),
        ({"boxes": [10, 10, 250, 40]}, "not inside the 200x150 image"),
        ({"boxes": [-20, 10, 50, 40]}, "not inside"),
        ({"boxes": [300, 300, 350, 350]}, "not inside"),
        ({"boxes": [10, 10, 10, 40]}, "positive area"),
        ({"boxes": [30, 10, 10, 40]}, "positive area"),
        ({"boxes": [[1, 2, 3]]}, r"\(M, 4\)"),
        ({"boxes": [10, 10, np.inf, 40]}, "infinite"),
        ({"boxes": [10, 10, 20, 40], "categories": ["mug", "can"]}, "2 entries for 1 objects"),
    ],
)
def test_bad_masks_and_boxes_are_rejected(predictor, image, kwargs, message):
    with pytest.raises(UserError, match=message):
        predictor.predict(image, K_FULL, **kwargs)


def test_boxes_on_the_image_border_are_clipped(predictor, image):
    (result,) = predictor.predict(image, K_FULL, boxes=[0.0, 0.0, 200.0, 150.0])  # corner style
    np.testing.assert_allclose(result.object_box, [0.0, 0.0, 199.5, 149.5])


def test_categories_and_scores_are_echoed(predictor, image):
    boxes = [[10, 10, 40, 40], [50, 50, 90, 80], [100, 20, 150, 60]]
    results = predictor.predict(
        image, K_FULL, boxes=boxes, categories=[6, "bowl", None], scores=[0.9, None, 0.5]
    )
    assert [(r.category, r.category_id) for r in results] == [("mug", 6), ("bowl", 2), (None, None)]
    assert [r.score for r in results] == [0.9, None, 0.5]
    pose = results[0].pose_dict()
    assert pose["quaternion_order"] == "xyzw" and pose["category"] == "mug"


def test_no_boxes_means_the_whole_image(predictor, image):
    (result,) = predictor.predict(image, K_FULL)
    np.testing.assert_allclose(result.object_box, [-0.5, -0.5, 199.5, 149.5])


def test_from_pretrained_round_trip(model, image, tmp_path):
    save_pretrained(model, tmp_path / "w", CATEGORIES)
    loaded = Predictor.from_pretrained(tmp_path / "w")
    box = [20, 30, 90, 110]
    a = Predictor(model).predict(image, K_FULL, boxes=box)[0]
    b = loaded.predict(image, K_FULL, boxes=box, categories=[1])[0]
    np.testing.assert_array_equal(a.points_canonical, b.points_canonical)
    np.testing.assert_array_equal(a.t, b.t)
    assert b.category == "bottle"


def test_bad_predictor_arguments(model):
    with pytest.raises(UserError, match="backend"):
        Predictor(model, backend="tensorrt")
    with pytest.raises(UserError, match="batch_size"):
        Predictor(model, batch_size=0)


REAL_SCENE = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "nocs-samples" / "Real"
    / "train" / "scene_1"
)  # fmt: skip
REAL_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])


@pytest.mark.real_data
@pytest.mark.skipif(not REAL_SCENE.is_dir(), reason="../shared/data (NOCS samples) not present")
def test_real_nocs_image_and_instance_masks(predictor):
    """A real 640x480 REAL275 frame and its instance masks (255 = background) through predict."""
    labels = np.asarray(Image.open(REAL_SCENE / "0000_mask.png"))
    ids = [int(v) for v in np.unique(labels) if v != 255]
    masks = [labels == v for v in ids]
    results = predictor.predict(REAL_SCENE / "0000_color.png", REAL_K, masks=masks)
    assert len(results) == len(ids) == 5
    for mask, result in zip(masks, results):
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        np.testing.assert_allclose(
            result.object_box, [cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5]
        )
        box, crop = result.object_box, result.crop_box
        assert crop[0] <= box[0] and crop[1] <= box[1] and crop[2] >= box[2] and crop[3] >= box[3]
        assert np.isfinite(result.points_camera).all() and result.s > 0


def test_models_trained_on_masked_crops_get_masked_crops(model, image):
    """``config.input_masked``: pixels outside the mask become 0 in the crop (as the loaders do);
    boxes alone warn; the unmasked model sees the background."""
    import copy

    from glissando.data.crops import crop_and_resize_mask
    from glissando.weights import weights_config

    masked_model = copy.deepcopy(model)
    masked_model.config = model.config.replace(input_masked=True)
    masked = Predictor(masked_model, weights_config(masked_model.config, CATEGORIES))
    plain = Predictor(model, weights_config(model.config, CATEGORIES))
    mask = np.zeros((150, 200), dtype=bool)
    mask[30:80, 50:70] = True
    mask[40:50, 60:64] = False  # a hole: the background shows through it
    (a,) = masked.predict(image, K_FULL, masks=mask)
    (b,) = plain.predict(image, K_FULL, masks=mask)
    h, w = model.config.image_size
    inside = crop_and_resize_mask(mask, a.crop_box, (w, h)) > 0
    assert 0 < inside.sum() < inside.size
    assert np.all(a.crop[~inside] == 0) and np.all(a.crop[inside] == b.crop[inside])
    assert np.abs(b.crop[~inside]).sum() > 0
    crop_hwc, K_crop = a.crop, a.K_crop
    expected = _forward(masked_model, crop_hwc, K_crop)
    np.testing.assert_allclose(a.t, expected.translation[0].numpy(), atol=1e-6)
    assert not np.allclose(a.points_canonical, b.points_canonical)
    with pytest.warns(UserWarning, match="masked crops"):
        (unmasked,) = masked.predict(
            image, K_FULL, boxes=[[49.5, 29.5, 69.5, 79.5]], box_mask="none"
        )
    assert unmasked.mask_source == "none" and unmasked.mask is None


def test_models_that_take_the_category_need_one_per_object(image):
    """``config.category_input``: categories (names or 1-based ids) reach the network; missing or
    unknown ones are refused, naming the argument."""
    from glissando.weights import weights_config

    model = perturbed_tiny_model(num_categories=6, category_templates=True, category_input=True)
    with torch.no_grad():
        model.category_templates.normal_(0.0, 0.1)
    predictor = Predictor(model, weights_config(model.config, CATEGORIES))
    boxes = [[40.5, 20.5, 90.5, 80.5], [100.5, 50.5, 160.5, 120.5]]
    by_name = predictor.predict(image, K_FULL, boxes=boxes, categories=["mug", "bottle"])
    by_id = predictor.predict(image, K_FULL, boxes=boxes, categories=[6, 1])
    for a, b in zip(by_name, by_id):
        np.testing.assert_array_equal(a.points_canonical, b.points_canonical)
    assert [p.category for p in by_name] == ["mug", "bottle"]
    assert [p.category_id for p in by_name] == [6, 1]
    with torch.inference_mode():
        expected = model(
            torch.from_numpy(by_name[0].crop.transpose(2, 0, 1).copy())[None].float(),
            torch.from_numpy(by_name[0].K_crop)[None].float(),
            category_id=torch.tensor([6]),
        )
    np.testing.assert_allclose(by_name[0].points_canonical, expected.points[0].numpy(), atol=1e-6)
    (other,) = predictor.predict(image, K_FULL, boxes=boxes[:1], categories=["can"])
    assert not np.allclose(other.points_canonical, by_name[0].points_canonical)
    # Without a category the head's most probable one is used, and said so.
    predicted = predictor.predict(image, K_FULL, boxes=boxes, categories=[None, "bottle"])
    assert predicted[0].category_source == "predicted"
    assert 1 / 6 <= predicted[0].category_probability <= 1
    assert predicted[0].category == CATEGORIES[predicted[0].category_id - 1]
    assert (predicted[1].category_source, predicted[1].category_probability) == ("given", None)
    (again,) = predictor.predict(image, K_FULL, boxes=boxes[:1], categories=[predicted[0].category])
    np.testing.assert_allclose(predicted[0].points_canonical, again.points_canonical, atol=1e-6)
    with pytest.raises(UserError, match=r"categories\[1\]"):
        predictor.predict(image, K_FULL, boxes=boxes, categories=["mug", "teapot"])
    with pytest.raises(UserError, match="category_id"):
        predictor.predict(image, K_FULL, boxes=boxes, categories=["mug", 7])
    crops = np.zeros((2, 3, *model.config.image_size), np.float32)
    K_crops = np.stack([by_name[0].K_crop] * 2)
    with pytest.raises(UserError, match="category_id"):
        predictor.run_crops(crops, K_crops)


@pytest.mark.parametrize("margin", [-0.99, 50.0, float("nan"), True, "0.1"])
def test_degenerate_crop_margins_are_refused(margin):
    from _tiny_model import perturbed_tiny_model

    with pytest.raises(UserError, match=r"crop_margin: expected a relative margin in \[-0.5, 3\]"):
        Predictor(perturbed_tiny_model(), crop_margin=margin)
