"""The interactive pages (glissando.pages): self-contained HTML, checked in headless Chromium.

Browser tests share one Chromium per module (xdist group "browser", so one worker runs them all):
the page loads with no console error and no network request, its 3-D canvas shows the clouds
(pixel statistics of a screenshot, against the same view with the clouds hidden), and the
overlay's points, where the browser draws them over the image, fall inside the object's mask.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from PIL import Image, ImageDraw

from _browser import browser, console_errors, requested_urls, screenshot
from glissando import cli, pages
from glissando.evaluation import pages as report_pages
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.predict import ObjectPrediction
from glissando.viz import box_corners
from glissando.weights import save_pretrained

pytestmark = pytest.mark.xdist_group("browser")

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
WIDTH, HEIGHT = 320, 240
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def driver():
    with browser() as driver:
        yield driver


def _rotation(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _box_object(index, extents, R, t, s, rng, count=600) -> ObjectPrediction:
    """An object whose canonical cloud lies on the surface of a box (a convex shape, so its
    projection fills the convex hull of its projected corners)."""
    extents = np.asarray(extents, float)
    points = rng.uniform(-0.5, 0.5, size=(count, 3)) * extents
    face = rng.integers(0, 3, size=count)
    points[np.arange(count), face] = np.sign(rng.normal(size=count)) * 0.5 * extents[face]
    points = points.astype(np.float32)
    camera = (s * points @ R.T + t).astype(np.float32)
    from scipy.spatial.transform import Rotation

    return ObjectPrediction(
        index=index,
        points_canonical=points,
        R=R.astype(np.float32),
        quaternion=Rotation.from_matrix(R).as_quat().astype(np.float32),  # xyzw
        t=np.asarray(t, np.float32),
        s=float(s),
        points_camera=camera,
        crop_box=np.array([0.0, 0.0, 10.0, 10.0]),
        object_box=np.array([0.0, 0.0, 10.0, 10.0]),
        K_crop=K.copy(),
        crop=np.zeros((8, 8, 3), np.float32),
        category=CATEGORIES[index],
        category_id=index + 1,
    )


def _scene():
    """An image with two box-shaped objects, their exact masks (filled convex hull of the
    projected box corners, drawn with Pillow, independently of the page) and the predictions."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(3)
    poses = [
        ([0.55, 0.6, 0.58], _rotation([1, 2, 0.5], 0.7), [-0.09, 0.02, 0.75]),
        ([0.7, 0.4, 0.6], _rotation([0.2, 1, 0.1], -0.5), [0.12, -0.03, 0.9]),
    ]
    objects = [_box_object(k, e, R, t, 0.3, rng) for k, (e, R, t) in enumerate(poses)]
    image = rng.integers(20, 60, size=(HEIGHT, WIDTH, 3)).astype(np.uint8)
    masks = []
    for obj in objects:
        corners = obj.s * box_corners(2 * np.abs(obj.points_canonical).max(axis=0)) @ obj.R.T
        uv = (corners + obj.t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        hull = uv[ConvexHull(uv).vertices]
        canvas = Image.new("L", (WIDTH, HEIGHT), 0)
        # Pillow's polygon takes pixel-edge coordinates (pixel (0, 0) spans [0, 1]^2); the
        # library's pixel centres are at integers: shift by half a pixel.
        ImageDraw.Draw(canvas).polygon([(u + 0.5, v + 0.5) for u, v in hull], fill=1)
        mask = np.asarray(canvas).astype(bool)
        masks.append(mask)
        image[mask] = (170, 170, 170)
    return image, masks, objects


def _load(driver, path) -> float:
    """Open a page from disk; returns its load time (navigation start to load end, ms)."""
    driver.get_log("browser"), driver.get_log("performance")  # drop earlier entries
    driver.get(path.resolve().as_uri())
    driver.execute_script(
        "return new Promise(function (done) { if (document.readyState === 'complete') done();"
        " else window.addEventListener('load', function () { done(); }); })"
    )
    return driver.execute_script(
        "var n = performance.getEntriesByType('navigation')[0]; return n.loadEventEnd;"
    )


def _assert_offline(driver, page) -> None:
    """No console error and no request but the page itself and inline data: URIs."""
    assert console_errors(driver) == []
    urls = requested_urls(driver)
    outside = [u for u in urls if not u.startswith("data:") and u != page.resolve().as_uri()]
    assert outside == [], f"the page requested {outside}"
    assert driver.execute_script("return performance.getEntriesByType('resource').length") == 0


def _colourful_pixels(image: np.ndarray) -> int:
    """Pixels whose channels differ by > 80 (NOCS-coloured points; the axes, grid and page
    are grey or pale)."""
    image = image.astype(int)
    return int(((image.max(axis=2) - image.min(axis=2)) > 80).sum())


def _scene_canvas_check(driver) -> None:
    """The 3-D view draws the objects: many coloured pixels, far fewer with only the (grey)
    camera frustum left visible."""
    element = driver.find_element("id", pages.SCENE_DIV_ID)
    shown = _colourful_pixels(screenshot(driver, element))
    driver.execute_script(
        "var gd = document.getElementById(arguments[0]);"
        "var idx = gd.data.map(function (t, i) { return i; }).filter(function (i) {"
        " return gd.data[i].name !== 'camera'; });"
        "return Plotly.restyle(gd, {visible: false}, idx);",
        pages.SCENE_DIV_ID,
    )
    hidden = _colourful_pixels(screenshot(driver, element))
    assert shown > 300, f"3-D view looks blank: {shown} coloured pixels"
    assert hidden < shown / 5, (shown, hidden)


def _weights(tmp_path):
    torch.manual_seed(0)
    folder = tmp_path / "weights"
    save_pretrained(GlissandoNet(GlissandoConfig.tiny()).eval(), folder, CATEGORIES)
    return folder


# ------------------------------------------------------------------------------------------------
# without a browser


def test_prediction_page_is_self_contained(tmp_path):
    image, _, objects = _scene()
    text = pages.prediction_page(image, K, objects, title="two <boxes>")
    assert "<title>two &lt;boxes&gt;</title>" in text
    assert not re.search(r"<script[^>]+src=", text) and not re.search(r"<link[^>]+href=", text)
    assert not re.search(r"""src=["']https?:""", text)
    assert text.count("Plotly.newPlot") == 2
    match = re.search(r'<script type="application/json" id="glissando-predictions">(.*?)</script>',
                      text, re.S)  # fmt: skip
    poses = json.loads(match.group(1))
    assert [p["category"] for p in poses] == ["bottle", "bowl"]
    np.testing.assert_allclose(poses[1]["t"], objects[1].t, rtol=1e-6)
    # The table: quaternion xyzw, t in metres, metric size.
    q = ", ".join(f"{v:.4f}" for v in objects[0].quaternion)
    assert f"<td>{q}</td>" in text
    assert "<td>0.120, -0.030, 0.900</td>" in text
    size = objects[0].s * np.ptp(objects[0].points_canonical, axis=0)
    assert " &times; ".join(f"{v:.3f}" for v in size) in text


def test_write_prediction_page_is_complete_or_absent(tmp_path, monkeypatch):
    image, _, objects = _scene()
    path = pages.write_prediction_page(tmp_path / "sub" / "page.html", image, K, objects)
    assert path.read_text().rstrip().endswith("</html>")
    assert sorted(p.name for p in path.parent.iterdir()) == ["page.html"]

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(pages, "prediction_page", broken)
    with pytest.raises(RuntimeError):
        pages.write_prediction_page(tmp_path / "other" / "page.html", image, K, objects)
    assert not (tmp_path / "other" / "page.html").exists()


def test_overlay_figure_projects_with_the_camera_convention():
    image, _, objects = _scene()
    fig = pages.overlay_figure(image, K, objects)
    points = [t for t in fig.data if t.type == "scatter" and t.mode == "markers"]
    assert [t.name for t in points] == ["0: bottle", "1: bowl"]
    uvw = objects[1].points_camera.astype(np.float64) @ K.T
    np.testing.assert_allclose(points[1].x, uvw[:, 0] / uvw[:, 2], rtol=1e-9)
    np.testing.assert_allclose(points[1].y, uvw[:, 1] / uvw[:, 2], rtol=1e-9)
    assert tuple(fig.layout.xaxis.range) == (-0.5, WIDTH - 0.5)
    assert tuple(fig.layout.yaxis.range) == (HEIGHT - 0.5, -0.5)  # v down


def test_camera_scene_has_the_frustum_to_the_farthest_object():
    _, _, objects = _scene()
    fig = pages.camera_scene_figure(K, (HEIGHT, WIDTH), objects)
    frustum = fig.data[0]
    z = np.array([v for v in frustum.z if v is not None])
    far = max(float(o.points_camera[:, 2].max()) for o in objects) * 1.05
    np.testing.assert_allclose(sorted(set(np.round(z, 9))), [0.0, round(far, 9)])
    # The far corners lie on the image corners' rays.
    x = np.array([v for v in frustum.x if v is not None])
    assert x.min() == pytest.approx(far * (-0.5 - 159.5) / 300.0)


# ------------------------------------------------------------------------------------------------
# in the browser


@pytest.mark.slow
def test_predict_html_page_loads_offline_and_draws_the_clouds(driver, tmp_path):
    image, masks, _ = _scene()
    Image.fromarray(image).save(tmp_path / "scene.png")
    labels = np.zeros((HEIGHT, WIDTH), np.uint8)
    for k, mask in enumerate(masks):
        labels[mask] = k + 1
    Image.fromarray(labels).save(tmp_path / "scene_mask.png")
    out = tmp_path / "out"
    code = cli.main(
        ["predict", str(_weights(tmp_path)), "--image", str(tmp_path / "scene.png"),
         "--intrinsics", "300", "300", "159.5", "119.5", "--mask", str(tmp_path / "scene_mask.png"),
         "--category", "mug", "--out", str(out), "--html"]
    )  # fmt: skip
    assert code == 0
    page = out / "scene" / "page.html"
    load_ms = _load(driver, page)
    assert load_ms > 0
    _assert_offline(driver, page)
    rows = driver.find_elements("css selector", "table.objects tbody tr")
    assert len(rows) == 2 and "mug" in rows[0].text
    # Both figures were drawn: the 2-D overlay (SVG image + markers), the 3-D scene (WebGL).
    assert driver.execute_script(
        "return document.querySelectorAll('#glissando-overlay .imagelayer image').length"
    ) == 1  # fmt: skip
    assert driver.execute_script(
        "return document.querySelectorAll('#glissando-scene canvas').length"
    )
    _scene_canvas_check(driver)


@pytest.mark.slow
def test_overlay_points_fall_inside_the_object_masks_as_drawn(driver, tmp_path):
    image, masks, objects = _scene()
    page = pages.write_prediction_page(tmp_path / "page.html", image, K, objects)
    _load(driver, page)
    _assert_offline(driver, page)
    # Where the browser drew each marker and the image (screen pixels), mapped back to image
    # pixels: a wrong axis direction, offset or aspect would move the points off their masks.
    drawn = driver.execute_script(
        "var root = document.getElementById(arguments[0]);"
        "var img = root.querySelector('.imagelayer image').getBoundingClientRect();"
        "var traces = root.querySelectorAll('.scatterlayer .trace');"
        "var out = [];"
        "traces.forEach(function (trace) {"
        " var pts = []; trace.querySelectorAll('path.point').forEach(function (p) {"
        "  var r = p.getBoundingClientRect(); pts.push([r.x + r.width / 2, r.y + r.height / 2]);"
        " }); if (pts.length) out.push(pts); });"
        "return {image: [img.x, img.y, img.width, img.height], traces: out};",
        pages.OVERLAY_DIV_ID,
    )
    x0, y0, w, h = drawn["image"]
    assert w / h == pytest.approx(WIDTH / HEIGHT, rel=0.01)
    assert len(drawn["traces"]) == 2
    for obj, mask, screen in zip(objects, masks, drawn["traces"]):
        screen = np.array(screen)
        assert len(screen) == len(obj.points_camera)
        u = (screen[:, 0] - x0) / w * WIDTH - 0.5
        v = (screen[:, 1] - y0) / h * HEIGHT - 0.5
        inside = mask[np.clip(np.round(v).astype(int), 0, HEIGHT - 1),
                      np.clip(np.round(u).astype(int), 0, WIDTH - 1)]  # fmt: skip
        # Rasterised edges and screen rounding: a handful of boundary points may miss by a pixel.
        assert inside.mean() > 0.97, inside.mean()
        # ... and the points cover the mask rather than a corner of it.
        assert np.ptp(u) > 0.8 * np.ptp(np.nonzero(mask)[1])


def _records(rng, count=10):
    records = []
    for i in range(count):
        gt = rng.uniform(-0.4, 0.4, size=(128, 3))
        records.append(
            {
                "category": CATEGORIES[i % 3],
                "image": rng.uniform(size=(3, 32, 32)).astype(np.float32),
                "points": gt,
                "R": _rotation([0, 1, 0], 0.3 * i),
                "t": np.array([0.0, 0.0, 0.8]),
                "s": 0.2,
                "pred_points": gt + rng.normal(scale=0.03, size=gt.shape),
                "R_pred": _rotation([0, 1, 0.2], 0.3 * i + 0.1),
                "t_pred": np.array([0.01, 0.0, 0.82]),
                "s_pred": 0.21,
                "chamfer_x1000": float(rng.uniform(1, 3)),
                "rot_err_deg": float(rng.uniform(0, 40)),
                "trans_err_cm": float(rng.uniform(0, 10)),
                "scale_err_pct": float(rng.uniform(0, 20)),
            }
        )
    return records


@pytest.mark.slow
def test_report_page_loads_offline_with_tables_samples_and_error_plots(driver, tmp_path):
    from selenium.webdriver.support.ui import WebDriverWait

    figure = tmp_path / "figures" / "qualitative.png"
    figure.parent.mkdir()
    Image.fromarray(np.full((20, 30, 3), 200, np.uint8)).save(figure)
    (tmp_path / "report.md").write_text(
        "# Glissando evaluation: camera_test\n\n| method | Chamfer x1000 |\n|:--|--:|\n"
        "| Glissando-Net | 1.81 |\n\n![qualitative](figures/qualitative.png)\n"
    )
    records = _records(np.random.default_rng(0))
    page = report_pages.write_report_page(
        tmp_path / "report.html", tmp_path / "report.md", records, CATEGORIES[:3], records[:3]
    )
    text = page.read_text()
    assert 'src="figures/' not in text and "data:image/png;base64," in text  # inlined
    _load(driver, page)
    _assert_offline(driver, page)
    cells = [c.text for c in driver.find_elements("css selector", "table td")]
    assert cells == ["Glissando-Net", "1.81"]
    # Error plots: one box per category in each of the four panels.
    boxes = driver.execute_script(
        "return document.getElementById('glissando-errors').data.filter(function (t) {"
        " return t.type === 'box'; }).length"
    )
    assert boxes == 4 * 3
    # Each sample: a canonical and a camera-frame scene, drawn once scrolled into view.
    for i in range(3):
        element = driver.find_element("id", f"glissando-sample-{i}")
        driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", element)
        WebDriverWait(driver, 60).until(
            lambda d, gd=element: d.execute_script(
                "var gd = arguments[0]; return !!(gd._fullLayout && gd._fullLayout.scene2 &&"
                " gd.querySelectorAll('canvas').length);",
                gd,
            )
        )
        assert _colourful_pixels(screenshot(driver, element)) > 300
    assert console_errors(driver) == []


def test_report_page_skips_samples_without_points(tmp_path):
    (tmp_path / "report.md").write_text("# report\n")
    records = _records(np.random.default_rng(1), count=2)
    for record in records:
        del record["points"]
    text = report_pages.report_page(tmp_path / "report.md", records, CATEGORIES[:2], records)
    assert "glissando-sample-0" not in text and "glissando-errors" in text
