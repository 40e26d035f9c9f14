"""``glissando app`` (glissando.app, Gradio): inputs, limits, binding, and the page end to end in
headless Chromium: upload an image and a mask, pick the category, run, the 3-D result appears,
and the downloaded PLY equals ``Predictor.predict`` on the same input."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import numpy as np
import pytest
from PIL import Image

from _tiny_model import perturbed_tiny_model
from glissando import cli
from glissando.app import (
    DEFAULT_HOST,
    box_from_clicks,
    default_intrinsics,
    parse_box,
    run_prediction,
)
from glissando.errors import UserError
from glissando.predict import Predictor
from glissando.weights import save_pretrained

gr = pytest.importorskip("gradio", reason="the app needs the [app] extra (gradio)")

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
WIDTH, HEIGHT = 160, 120
#: The uploaded mask's name as the file component shows it.
MASK_NAME = "#mask-input td.filename[aria-label='%s']"


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    folder = tmp_path_factory.mktemp("weights")
    net = perturbed_tiny_model(num_categories=6, category_input=True)
    save_pretrained(net, folder, CATEGORIES)
    return folder


@pytest.fixture(scope="module")
def predictor(weights):
    return Predictor.from_pretrained(weights)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)).save(
        folder / "scene.png"
    )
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


# ------------------------------------------------------------------------------------------------
# without a browser


def test_default_intrinsics_centre_the_principal_point():
    fx, fy, cx, cy = default_intrinsics(640, 480)
    assert (fx, fy, cx, cy) == (577.5, 577.5, 319.5, 239.5)  # NOCS CAMERA's intrinsics
    assert default_intrinsics(320, 100) == (288.75, 288.75, 159.5, 49.5)


def test_boxes_from_text_and_from_two_clicks():
    assert parse_box("10, 20 30.5 40") == [10.0, 20.0, 30.5, 40.0]
    for bad in ("1 2 3", "a b c d", "1 2 3 4 5"):
        with pytest.raises(UserError, match="box: expected 4 numbers"):
            parse_box(bad)
    # Clicked pixels (centres) in any order -> the pixel-edge box holding both.
    assert box_from_clicks((30, 40), (10, 20)) == [9.5, 19.5, 30.5, 40.5]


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
    assert result.overlay.shape == (HEIGHT, WIDTH, 3)
    assert "2 object(s)" in result.summary
    pose = json.loads((result.folder / "object_00" / "pose.json").read_text())
    assert pose["category"] == "mug"
    np.testing.assert_allclose(np.array(pose["K"])[[0, 1, 0, 1], [0, 1, 2, 2]],
                               default_intrinsics(WIDTH, HEIGHT))  # fmt: skip
    reference = predictor.predict(
        scene / "scene.png",
        default_intrinsics(WIDTH, HEIGHT),
        masks=[np.asarray(Image.open(scene / "scene_mask.png")) == v for v in (1, 2)],
        categories=["mug", "mug"],
    )
    for k, obj in enumerate(reference):
        ply = (result.folder / f"object_{k:02d}" / "camera.ply").read_bytes()
        np.testing.assert_array_equal(_read_ply_xyz(ply), obj.points_camera)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(image_path=None), "no image: upload an image first"),
        (dict(mask_path=None), "no object: upload a mask image, or type or draw a box"),
        (dict(box="10 10 50 50"), "by a mask or by a box, not both"),
        (dict(mask_path=None, box="10 10 5"), "box: expected 4 numbers"),
        (dict(mask_path=None, box="10 10 500 50"), "box is not inside the 160x120 image"),
        (dict(mask_path="wrong_size_mask.png"), "does not match the image size 160x120"),
        (dict(category="teapot"), "give one of"),
        (dict(intrinsics=(-1.0, 100.0, 80.0, 60.0)), "focal lengths must be positive"),
        (dict(max_side=100), "image is 160x120 pixels; this app accepts at most 100"),
        (dict(image_path="scene_mask.png.missing"), "cannot read image"),
    ],
)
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
    result = run_prediction(
        predictor, scene / "scene.png", None, tmp_path, mask_path=scene / "scene_mask.png"
    )
    assert {p.category_source for p in result.predictions} == {"predicted"}
    assert all(p.category in CATEGORIES for p in result.predictions)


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
        fx = default_intrinsics(WIDTH, HEIGHT)[0]
        wait.until(lambda d: find("#fx input").get_attribute("value") == f"{fx:g}")
        assert find("#cx input").get_attribute("value") == "79.5"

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
        default_intrinsics(WIDTH, HEIGHT),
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
