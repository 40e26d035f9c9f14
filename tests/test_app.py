"""``glissando app`` (glissando.app, Gradio): inputs, limits, binding, and the page end to end in
headless Chromium: upload an image and a mask, pick the category, run, the 3-D result appears,
and the downloaded PLY equals ``Predictor.predict`` on the same input; and the photo path with
only boxes (two clicks and a typed one): intrinsics from the photo with their source, GrabCut
masks shown, the category predicted."""

from __future__ import annotations

import io
import json
import math
import urllib.error
import urllib.request

import numpy as np
import pytest
from PIL import Image

from _tiny_model import perturbed_tiny_model
from glissando import cli
from glissando.app import (
    DEFAULT_HOST,
    box_click,
    box_from_clicks,
    parse_box,
    parse_boxes,
    run_prediction,
)
from glissando.errors import UserError
from glissando.predict import Predictor
from glissando.predict_camera import FULL_FRAME_DIAGONAL_MM, fov_intrinsics, photo_intrinsics
from glissando.predict_masks import filled_box_mask
from glissando.viz import OBJECT_COLORS
from glissando.weights import save_pretrained

gr = pytest.importorskip("gradio", reason="the app needs the [app] extra (gradio)")

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
WIDTH, HEIGHT = 160, 120
#: The uploaded mask's name as the file component shows it.
MASK_NAME = "#mask-input td.filename[aria-label='%s']"
#: Boxes around the scene's two objects (pixel edges, drawn loosely).
BOXES = ([25.5, 15.5, 74.5, 64.5], [85.5, 65.5, 154.5, 114.5])
#: The EXIF photo's 35 mm equivalent focal length.
FOCAL_35MM = 26


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A model like the demo's: trained on masked crops (a box gets a GrabCut mask), with the
    category as input and the category head (an object without a category gets the predicted
    one)."""
    folder = tmp_path_factory.mktemp("weights")
    net = perturbed_tiny_model(num_categories=6, category_input=True, input_masked=True)
    save_pretrained(net, folder, CATEGORIES)
    return folder


@pytest.fixture(scope="module")
def predictor(weights):
    return Predictor.from_pretrained(weights)


def _scene_pixels() -> np.ndarray:
    """Two bright objects (where the label image has 1 and 2) on a dull textured background."""
    rng = np.random.default_rng(0)
    pixels = (rng.random((HEIGHT, WIDTH, 3)) * 60 + 40).astype(np.uint8)
    pixels[20:60, 30:70] = [220, 60, 40]
    pixels[70:110, 90:150] = [40, 200, 220]
    return pixels


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    Image.fromarray(_scene_pixels()).save(folder / "scene.png")  # PNG: no EXIF
    exif = Image.Exif()
    exif[0xA405] = FOCAL_35MM  # FocalLengthIn35mmFilm, as phones write it
    Image.fromarray(_scene_pixels()).save(folder / "photo.jpg", exif=exif, quality=95)
    labels = np.zeros((HEIGHT, WIDTH), np.uint8)
    labels[20:60, 30:70] = 1
    labels[70:110, 90:150] = 2
    Image.fromarray(labels).save(folder / "scene_mask.png")
    Image.fromarray(np.ones((HEIGHT + 1, WIDTH), np.uint8)).save(folder / "wrong_size_mask.png")
    return folder


def _read_ply_xyz(data: bytes) -> np.ndarray:
    lines = data.decode("ascii").splitlines()
    start = lines.index("end_header") + 1
    return np.array([[float(v) for v in line.split()[:3]] for line in lines[start:]], np.float32)


def _boxes_text(boxes, separator="\n") -> str:
    return separator.join(" ".join(f"{v:g}" for v in box) for box in boxes)


# ------------------------------------------------------------------------------------------------
# without a browser


def test_boxes_from_text_and_from_two_clicks():
    assert parse_box("10, 20 30.5 40") == [10.0, 20.0, 30.5, 40.0]
    for bad in ("1 2 3", "a b c d", "1 2 3 4 5"):
        with pytest.raises(UserError, match="box: expected 4 numbers"):
            parse_box(bad)
    # Clicked pixels (centres) in any order -> the pixel-edge box holding both.
    assert box_from_clicks((30, 40), (10, 20)) == [9.5, 19.5, 30.5, 40.5]


def test_the_box_field_takes_one_box_per_line_or_separated_by_semicolons():
    expected = [[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [9.0, 10.0, 11.0, 12.0]]
    assert parse_boxes("1 2 3 4\n5, 6, 7, 8\n\n9 10 11 12\n") == expected
    assert parse_boxes("1 2 3 4; 5 6 7 8;9 10 11 12") == expected
    assert parse_boxes("1 2 3 4; 5 6 7 8\n9 10 11 12") == expected
    assert parse_boxes("") == parse_boxes(None) == []
    with pytest.raises(UserError, match=r"^box 2: expected 4 numbers 'x0 y0 x1 y1', got 3"):
        parse_boxes("1 2 3 4\n5 6 7")
    with pytest.raises(UserError, match=r"^box 3: expected 4 numbers.*got 'a b c d'"):
        parse_boxes("1 2 3 4; 5 6 7 8; a b c d")
    with pytest.raises(UserError, match=r"box 1: .*got 8 .*one box per line"):
        parse_boxes("1 2 3 4 5 6 7 8")


def test_two_clicks_add_a_box_after_the_ones_there():
    state, text = box_click(None, "", (30, 40))
    assert text == "29.5 39.5 30.5 40.5"  # the first corner's pixel, shown at once
    state, text = box_click(state, text, (10, 20))
    assert (state, text) == (None, "9.5 19.5 30.5 40.5")
    # Two more clicks append a second box rather than replacing the first.
    state, text = box_click(None, text, (100, 60))
    assert text == "9.5 19.5 30.5 40.5\n99.5 59.5 100.5 60.5"
    state, text = box_click(state, text, (120, 90))
    assert text == "9.5 19.5 30.5 40.5\n99.5 59.5 120.5 90.5"
    assert parse_boxes(text) == [[9.5, 19.5, 30.5, 40.5], [99.5, 59.5, 120.5, 90.5]]
    # A line typed between the two clicks stays; the box goes after it.
    state, text = box_click(None, "1 1 5 5", (50, 50))
    state, text = box_click(state, text + "\n2 2 6 6", (60, 60))
    assert text.split("\n") == ["1 1 5 5", "49.5 49.5 50.5 50.5", "2 2 6 6", "49.5 49.5 60.5 60.5"]


def test_run_prediction_writes_what_predict_html_writes(predictor, scene, tmp_path):
    result = run_prediction(
        predictor,
        scene / "scene.png",
        None,
        tmp_path,
        mask_path=scene / "scene_mask.png",
        category="mug",
    )
    names = sorted(str(p.relative_to(result.folder)) for p in result.files)
    expected = ["overlay.png", "page.html", "predictions.json"]
    for k in range(2):
        expected += [f"object_{k:02d}/{n}" for n in ("camera.ply", "canonical.ply", "overlay.png",
                                                     "pose.json")]  # fmt: skip
    assert names == sorted(expected)
    assert result.overlay.shape == result.masks.shape == (HEIGHT, WIDTH, 3)
    assert result.summary.startswith("2 object(s)")
    pose = json.loads((result.folder / "object_00" / "pose.json").read_text())
    assert pose["category"] == "mug"
    camera = photo_intrinsics(scene / "scene.png", warn=False)
    np.testing.assert_allclose(pose["K"], camera.K)
    reference = predictor.predict(
        scene / "scene.png",
        camera.K,
        masks=[np.asarray(Image.open(scene / "scene_mask.png")) == v for v in (1, 2)],
        categories=["mug", "mug"],
    )
    for k, obj in enumerate(reference):
        ply = (result.folder / f"object_{k:02d}" / "camera.ply").read_bytes()
        np.testing.assert_array_equal(_read_ply_xyz(ply), obj.points_camera)


def test_run_prediction_with_several_boxes_masks_each_and_shows_the_masks(
    predictor, scene, tmp_path
):
    """Boxes alone, as `glissando predict --box ... --box ...`: one object per box, each crop
    masked by GrabCut, the masks shown tinted over the photo (one colour per object), and the
    files of `predict` including each object's mask.png."""
    result = run_prediction(predictor, scene / "scene.png", None, tmp_path, box=_boxes_text(BOXES))
    assert len(result.predictions) == 2
    assert [p.mask_source for p in result.predictions] == ["grabcut", "grabcut"]
    camera = photo_intrinsics(scene / "scene.png", warn=False)
    reference = predictor.predict(scene / "scene.png", camera.K, boxes=list(BOXES))
    for got, want in zip(result.predictions, reference):
        np.testing.assert_array_equal(got.mask, want.mask)
        np.testing.assert_array_equal(got.points_camera, want.points_camera)
    for k in range(2):
        assert (result.folder / f"object_{k:02d}" / "mask.png").is_file()
    assert result.summary.count("mask by grabcut from the box") == 2
    # The masks image: each object's mask pixels tinted towards its colour, the rest as the
    # photo, but the outlines of the boxes.
    photo = _scene_pixels().astype(float)
    shown = result.masks.astype(float)
    for k, p in enumerate(result.predictions):
        inside = p.mask & ~_outline(BOXES[k])
        assert inside.sum() > 500
        toward = np.abs(shown[inside] - OBJECT_COLORS[k]).mean()
        assert toward < np.abs(photo[inside] - OBJECT_COLORS[k]).mean() - 20
    untouched = ~(result.predictions[0].mask | result.predictions[1].mask)
    for box in BOXES:
        untouched &= ~_outline(box)
    np.testing.assert_array_equal(shown[untouched], photo[untouched])


def _outline(box, width: int = 2) -> np.ndarray:
    """The pixels a box's outline may cover (its edge band, ``width`` pixels each way)."""
    x0, y0, x1, y1 = box
    outer = filled_box_mask([x0 - width, y0 - width, x1 + width, y1 + width], WIDTH, HEIGHT)
    inner = filled_box_mask([x0 + width, y0 + width, x1 - width, y1 - width], WIDTH, HEIGHT)
    return outer & ~inner


def test_box_mask_none_keeps_the_background_and_shows_the_box(predictor, scene, tmp_path):
    """The app's equivalent of `glissando predict --box-mask none`: no GrabCut, the crop keeps
    the background, and the masks image shows the box itself."""
    with pytest.raises(UserError, match="box mask: expected one of grabcut, none"):
        run_prediction(predictor, scene / "scene.png", None, tmp_path, box="1 1 9 9", box_mask="x")
    box = BOXES[0]
    result = run_prediction(
        predictor, scene / "scene.png", None, tmp_path, box=_boxes_text([box]), box_mask="none"
    )
    (prediction,) = result.predictions
    assert prediction.mask_source == "none" and prediction.mask is None
    assert "no mask (box crop)" in result.summary
    assert "box\\_mask is 'none'" in result.summary  # the Predictor's warning, as a note
    assert not (result.folder / "object_00" / "mask.png").exists()
    tinted = np.any(result.masks != _scene_pixels(), axis=2)
    np.testing.assert_array_equal(tinted, filled_box_mask(box, WIDTH, HEIGHT))


def test_intrinsics_from_the_photos_exif_with_their_source(predictor, scene, tmp_path):
    """Empty intrinsics: what `glissando predict` takes without --intrinsics, the photo's EXIF
    here, named in the summary, pose.json and the page."""
    result = run_prediction(predictor, scene / "photo.jpg", None, tmp_path, box=_boxes_text(BOXES))
    source = f"exif: FocalLengthIn35mmFilm {FOCAL_35MM} mm"
    assert result.intrinsics_source == source
    focal = FOCAL_35MM * math.hypot(WIDTH, HEIGHT) / FULL_FRAME_DIAGONAL_MM
    pose = json.loads((result.folder / "object_01" / "pose.json").read_text())
    assert pose["K_source"] == source
    np.testing.assert_allclose(np.array(pose["K"])[[0, 1, 0, 1], [0, 1, 2, 2]],
                               [focal, focal, (WIDTH - 1) / 2, (HEIGHT - 1) / 2])  # fmt: skip
    assert f"fx={focal:.1f}" in result.summary and source in result.summary
    assert source in (result.folder / "page.html").read_text()
    # The same four values typed in are "given".
    typed = (focal, focal, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
    given = run_prediction(predictor, scene / "photo.jpg", typed, tmp_path, box="30 20 70 60")
    assert given.intrinsics_source == "given" and "(given)" in given.summary


def test_intrinsics_of_a_photo_without_exif_are_the_field_of_view_guess(predictor, scene, tmp_path):
    result = run_prediction(
        predictor, scene / "scene.png", (None,) * 4, tmp_path, box=_boxes_text(BOXES)
    )
    assert result.intrinsics_source == "guess: 60 deg horizontal FOV (no EXIF)"
    assert result.intrinsics_source in result.summary and "a guess" in result.summary
    pose = json.loads((result.folder / "object_00" / "pose.json").read_text())
    assert pose["K_source"] == result.intrinsics_source
    np.testing.assert_allclose(pose["K"], fov_intrinsics(WIDTH, HEIGHT).K)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(image_path=None), "no image: upload an image first"),
        (dict(mask_path=None), "no object: upload a mask image, or type or draw a box"),
        (dict(mask_path=None, box=" ;\n"), "no object: the box field holds no box"),
        (dict(box="10 10 50 50"), "by a mask or by boxes, not both"),
        (dict(mask_path=None, box="10 10 5"), "box 1: expected 4 numbers"),
        (dict(mask_path=None, box="10 10 500 50"), r"box 1 \(10 10 500 50\): box is not inside "
                                                    "the 160x120 image"),
        # A bad second box is named as such, whatever the first.
        (dict(mask_path=None, box="10 10 50 50\n100 10 500 50"),
         r"^box 2 \(100 10 500 50\): box is not inside the 160x120 image"),
        (dict(mask_path=None, box="10 10 50 50; 20 20 60"), r"^box 2: expected 4 numbers"),
        (dict(mask_path=None, box="10 10 50 50\n20 20 20.5 60"),
         r"^box 2 \(20 20 20.5 60\): box is 0.5 x 40 pixels; each side must be at least 1"),
        (dict(mask_path="wrong_size_mask.png"), "does not match the image size 160x120"),
        (dict(category="teapot"), "give one of"),
        (dict(intrinsics=(-1.0, 100.0, 80.0, 60.0)), "focal lengths must be positive"),
        (dict(intrinsics=(100.0, None, 80.0, None)), r"^intrinsics: fy, cy empty: give all four"),
        (dict(max_side=100), "image is 160x120 pixels; this app accepts at most 100"),
        (dict(image_path="scene_mask.png.missing"), "cannot read image"),
    ],
)  # fmt: skip
def test_run_prediction_explains_bad_input(predictor, scene, tmp_path, kwargs, message):
    arguments = dict(
        image_path=scene / "scene.png",
        intrinsics=None,
        mask_path=scene / "scene_mask.png",
        box=None,
        category="mug",
    )
    arguments.update(kwargs)
    for key in ("mask_path", "image_path"):
        if isinstance(arguments[key], str):
            arguments[key] = scene / arguments[key]
    image_path, intrinsics = arguments.pop("image_path"), arguments.pop("intrinsics")
    with pytest.raises(UserError, match=message):
        run_prediction(predictor, image_path, intrinsics, tmp_path, **arguments)
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_run_prediction_without_a_category_uses_the_predicted_one(predictor, scene, tmp_path):
    """A model with the category head names the objects given without a category (the
    Predictor's rule), and the results say so."""
    result = run_prediction(predictor, scene / "scene.png", None, tmp_path, box=_boxes_text(BOXES))
    assert {p.category_source for p in result.predictions} == {"predicted"}
    assert all(p.category in CATEGORIES for p in result.predictions)
    assert result.table_html.count(", predicted (p = ") == 2
    assert result.summary.count("(predicted, p=") == 2


def test_app_command_binds_loopback_by_default():
    parser = cli.build_parser()
    args = parser.parse_args(["app", "weights/"])
    assert args.host == DEFAULT_HOST == "127.0.0.1"
    assert args.max_file_size_mb > 0 and args.max_side >= 1024


def test_app_command_reports_bad_arguments(tmp_path, capsys):
    assert cli.main(["app", str(tmp_path / "missing"), "--port", "0"]) == 2
    assert "--port: must be in 1..65535" in capsys.readouterr().err
    assert cli.main(["app", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# served, and in the browser


@pytest.fixture(scope="module")
def served(predictor, tmp_path_factory):
    from glissando.app import serve

    app = serve(
        predictor,
        tmp_path_factory.mktemp("app-runs"),
        port=None,
        max_file_size_mb=1,
        block=False,
    )
    yield app
    app.close()


def test_served_app_listens_on_loopback_and_limits_uploads(served):
    assert served.local_url.startswith("http://127.0.0.1:")
    assert served.server_name == "127.0.0.1"
    boundary = "glissando-test-boundary"

    def upload(size: int):
        body = (
            (
                f'--{boundary}\r\nContent-Disposition: form-data; name="files"; '
                f'filename="big.png"\r\nContent-Type: image/png\r\n\r\n'
            ).encode()
            + b"\0" * size
            + f"\r\n--{boundary}--\r\n".encode()
        )
        request = urllib.request.Request(
            served.local_url + "gradio_api/upload",
            data=body,
            headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        )
        return urllib.request.urlopen(request, timeout=30)

    with upload(1000) as response:  # a small upload passes
        assert response.status == 200
    with pytest.raises(urllib.error.HTTPError) as error:
        upload(2 * 1024 * 1024)
    assert error.value.code == 413
    assert "maximum allowed size" in error.value.read().decode()


def _field(element) -> float | None:
    """A number field's value, None while empty."""
    value = element.get_attribute("value")
    return float(value) if value else None


def _click_pixel(driver, shown, u: int, v: int) -> None:
    """Click the pixel ``(u, v)`` of the input image shown at its natural size."""
    from selenium.webdriver.common.action_chains import ActionChains

    width, height = shown.size["width"], shown.size["height"]
    dx = (u + 0.5) * width / WIDTH - width / 2  # offsets from the element's centre
    dy = (v + 0.5) * height / HEIGHT - height / 2
    ActionChains(driver).move_to_element_with_offset(shown, dx, dy).click().perform()


@pytest.mark.slow
@pytest.mark.xdist_group("browser")
def test_app_end_to_end_in_the_browser(served, predictor, scene):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    from _browser import browser, console_errors, requested_urls

    with browser() as driver:
        wait = WebDriverWait(driver, 90)
        driver.get(served.local_url)

        def find(selector):
            return driver.find_element(By.CSS_SELECTOR, selector)

        def body_text():
            return driver.find_element(By.TAG_NAME, "body").text

        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#image-input input[type=file]"))
        # The page renders its components one by one: on a loaded machine the button can come
        # after the file input.
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#run"))
        # Run with nothing uploaded: a message, not a trace.
        find("#run").click()
        wait.until(lambda d: "no image: upload an image first" in body_text())
        assert "Traceback" not in body_text()

        find("#image-input input[type=file]").send_keys(str(scene / "scene.png"))
        # Prefilled as `glissando predict` takes them: no EXIF in a PNG, so the guess, named.
        fx = fov_intrinsics(WIDTH, HEIGHT).K[0, 0]
        wait.until(lambda d: _field(find("#fx input")) == pytest.approx(fx, abs=1e-3))
        assert find("#cx input").get_attribute("value") == "79.5"
        wait.until(lambda d: "a guess (60 deg horizontal FOV (no EXIF))"
                   in find("#intrinsics-source").text)  # fmt: skip

        # Two clicks on the image draw a box (pixel-edge coordinates of the clicked pixels).
        shown = find("#image-input img")
        driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", shown)
        width, height = shown.size["width"], shown.size["height"]
        assert width / height == pytest.approx(WIDTH / HEIGHT, rel=0.02)
        box_field = find("#box-input textarea, #box-input input")
        for fraction in (-0.25, 0.25):
            ActionChains(driver).move_to_element_with_offset(
                shown, fraction * width, fraction * height
            ).click().perform()
        wait.until(lambda d: len(box_field.get_attribute("value").split()) == 4
                   and float(box_field.get_attribute("value").split()[2]) > 100)  # fmt: skip
        box = [float(v) for v in box_field.get_attribute("value").split()]
        np.testing.assert_allclose(box, [39.5, 29.5, 120.5, 90.5], atol=2.0)
        box_field.send_keys(Keys.CONTROL, "a")
        box_field.send_keys(Keys.DELETE)
        wait.until(lambda d: box_field.get_attribute("value") == "")

        # A mask of the wrong size: the message names the problem.
        find("#mask-input input[type=file]").send_keys(str(scene / "wrong_size_mask.png"))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, MASK_NAME % "wrong_size_mask.png"))
        find("#category-input").find_element(By.XPATH, ".//label[normalize-space()='mug']").click()
        find("#run").click()
        wait.until(lambda d: "does not match the image size 160x120" in body_text())

        find("#mask-input button[aria-label='Clear']").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#mask-input input[type=file]"))
        find("#mask-input input[type=file]").send_keys(str(scene / "scene_mask.png"))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, MASK_NAME % "scene_mask.png"))
        driver.get_log("performance")
        find("#run").click()
        # The 3-D result (a WebGL scene with both objects), the table and the downloads appear.
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#scene-output canvas"))
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#files-output a")) >= 11)
        assert "2 object(s)" in find("#summary-output").text
        names = driver.execute_script(
            "var gd = document.querySelector('#scene-output .js-plotly-plot');"
            "return gd.data.map(function (t) { return t.name; });"
        )
        assert {"0: mug", "1: mug", "camera"} <= set(names)
        assert len(driver.find_elements(By.CSS_SELECTOR, "#table-output table tbody tr")) == 2
        links = {
            a.get_attribute("href"): a.text
            for a in driver.find_elements(By.CSS_SELECTOR, "#files-output a")
        }
        assert console_errors(driver) == []
        outside = [u for u in requested_urls(driver) if not u.startswith(served.local_url)
                   and not u.startswith(("data:", "blob:"))]  # fmt: skip
        assert outside == [], outside

    # The downloaded clouds equal Predictor.predict on the same input.
    reference = predictor.predict(
        scene / "scene.png",
        fov_intrinsics(WIDTH, HEIGHT).K,
        masks=[np.asarray(Image.open(scene / "scene_mask.png")) == v for v in (1, 2)],
        categories=["mug", "mug"],
    )
    camera_links = sorted(h for h in links if h.endswith("camera.ply"))
    assert len(camera_links) == 2
    downloaded = []
    for href in camera_links:
        with urllib.request.urlopen(href, timeout=30) as response:
            downloaded.append(_read_ply_xyz(response.read()))
    downloaded.sort(key=lambda xyz: float(xyz[:, 0].mean()))
    expected = sorted((o.points_camera for o in reference), key=lambda xyz: float(xyz[:, 0].mean()))
    for got, want in zip(downloaded, expected):
        np.testing.assert_array_equal(got, want)


@pytest.mark.slow
@pytest.mark.xdist_group("browser")
def test_app_photo_with_only_boxes_in_the_browser(served, scene):
    """The path of `glissando predict --image photo.jpg --box ...` on the page: upload a photo
    with EXIF, draw a box by two clicks and type a second, leave the category and intrinsics as
    they come, run: the summary names the intrinsics' source, the masks used are shown, the
    3-D scene appears and the table says "predicted"."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    from _browser import browser, console_errors, requested_urls

    source = f"exif: FocalLengthIn35mmFilm {FOCAL_35MM} mm"
    focal = FOCAL_35MM * math.hypot(WIDTH, HEIGHT) / FULL_FRAME_DIAGONAL_MM
    with browser() as driver:
        wait = WebDriverWait(driver, 90)
        driver.get(served.local_url)

        def find(selector):
            return driver.find_element(By.CSS_SELECTOR, selector)

        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#image-input input[type=file]"))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#run"))
        find("#image-input input[type=file]").send_keys(str(scene / "photo.jpg"))
        # The intrinsics come prefilled from the photo's EXIF, and the page says so.
        wait.until(lambda d: _field(find("#fx input")) == pytest.approx(focal, abs=1e-3))
        assert _field(find("#fy input")) == pytest.approx(focal, abs=1e-3)
        wait.until(lambda d: f"EXIF (FocalLengthIn35mmFilm {FOCAL_35MM} mm)"
                   in find("#intrinsics-source").text)  # fmt: skip
        # The category is left to the model, the box mask to GrabCut.
        checked = "input[type=radio]:checked"
        assert find(f"#category-input {checked}").get_attribute("value") == "predicted by the model"
        assert find(f"#box-mask-input {checked}").get_attribute("value") == "grabcut"

        # A box by two clicks (around the first object), then a second typed on a new line.
        shown = find("#image-input img")
        driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", shown)
        box_field = find("#box-input textarea")
        _click_pixel(driver, shown, 26, 16)
        wait.until(lambda d: len(box_field.get_attribute("value").split()) == 4)
        _click_pixel(driver, shown, 73, 63)
        wait.until(lambda d: len(box_field.get_attribute("value").split()) == 4
                   and float(box_field.get_attribute("value").split()[2]) > 60)  # fmt: skip
        drawn = [float(v) for v in box_field.get_attribute("value").split()]
        np.testing.assert_allclose(drawn, [25.5, 15.5, 73.5, 63.5], atol=2.0)
        box_field.send_keys(Keys.END, Keys.ENTER, _boxes_text(BOXES[1:]))
        wait.until(lambda d: len(parse_boxes(box_field.get_attribute("value"))) == 2)

        driver.get_log("performance")
        find("#run").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#scene-output canvas"))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#masks-output img"))
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#table-output tbody tr")) == 2)
        summary = find("#summary-output").text
        assert "2 object(s)" in summary
        assert f"fx={focal:.1f}" in summary and f"({source})" in summary
        assert summary.count("mask by grabcut from the box") == 2
        rows = driver.find_elements(By.CSS_SELECTOR, "#table-output tbody tr")
        assert all("predicted (p = " in row.text for row in rows)
        masks_src = find("#masks-output img").get_attribute("src")
        links = [
            a.get_attribute("href")
            for a in driver.find_elements(By.CSS_SELECTOR, "#files-output a")
        ]
        assert "Traceback" not in driver.find_element(By.TAG_NAME, "body").text
        assert console_errors(driver) == []
        outside = [u for u in requested_urls(driver) if not u.startswith(served.local_url)
                   and not u.startswith(("data:", "blob:"))]  # fmt: skip
        assert outside == [], outside

    # The masks image shown: each object's GrabCut pixels tinted in its colour.
    with urllib.request.urlopen(masks_src, timeout=30) as response:
        masks = np.asarray(Image.open(io.BytesIO(response.read())).convert("RGB")).astype(float)
    assert masks.shape == (HEIGHT, WIDTH, 3)
    photo = np.asarray(Image.open(scene / "photo.jpg").convert("RGB")).astype(float)
    inner = ((slice(25, 55), slice(35, 65)), (slice(75, 105), slice(95, 145)))  # of each object
    for k, (rows, cols) in enumerate(inner):
        color = np.array(OBJECT_COLORS[k], float)
        got = np.abs(masks[rows, cols] - color).mean()
        assert got < np.abs(photo[rows, cols] - color).mean() - 20, k
    # pose.json names the same source.
    poses = [h for h in links if h.endswith("pose.json")]
    assert len(poses) == 2
    with urllib.request.urlopen(poses[0], timeout=30) as response:
        assert json.loads(response.read())["K_source"] == source
