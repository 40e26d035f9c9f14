"""Bad uploads to the served app (on 127.0.0.1): a decompression bomb, a file that is not an
image and a file above the upload limit each get a clear message, and the app keeps serving."""

from __future__ import annotations

import os
import urllib.error
import urllib.request

import numpy as np
import pytest
from PIL import Image

from _tiny_model import perturbed_tiny_model
from glissando.predict import Predictor
from glissando.weights import save_pretrained

gr = pytest.importorskip("gradio", reason="the app needs the [app] extra (gradio)")
gradio_client = pytest.importorskip("gradio_client")

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("uploads")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)).save(folder / "ok.png")
    Image.new("L", (12000, 12000)).save(folder / "bomb.png")  # 140 kB, 144 MP decoded
    Image.new("1", (14000, 14000)).save(folder / "bigger_bomb.png")  # 196 MP: Pillow refuses
    (folder / "text.png").write_text("this is not an image\n")
    (folder / "huge.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(2 * 1024 * 1024))
    return folder


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from glissando.app import serve

    weights = tmp_path_factory.mktemp("weights")
    save_pretrained(perturbed_tiny_model(), weights, CATEGORIES)
    app = serve(
        Predictor.from_pretrained(weights),
        tmp_path_factory.mktemp("runs"),
        port=None,
        max_file_size_mb=1,
        block=False,
    )
    assert app.local_url.startswith("http://127.0.0.1:")
    downloads = tmp_path_factory.mktemp("downloads")
    yield app, gradio_client.Client(app.local_url, verbose=False, download_files=str(downloads))
    app.close()


def _run(client, image):
    return client.predict(
        gradio_client.handle_file(str(image)), None, None, None, None, None, "10 10 50 50", None,
        api_name="/on_run",
    )  # fmt: skip


def _served_ok(client, files) -> None:
    assert _run(client, files / "ok.png")[4].startswith("1 object(s)")


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("bomb.png", r"bomb\.png: image is 12000x12000 pixels; this app accepts at most 4096"),
        ("bigger_bomb.png", r"bigger_bomb\.png: cannot read image: a decompression bomb"),
        ("text.png", r"text\.png: cannot read image: not an image file"),
    ],
)
def test_bad_image_upload_gets_a_message_and_the_app_keeps_serving(client, files, name, message):
    _, api = client
    with pytest.raises(gradio_client.exceptions.AppError, match=message):
        _run(api, files / name)
    _served_ok(api, files)


def test_upload_above_the_limit_is_refused_and_the_app_keeps_serving(client, files):
    app, api = client
    boundary = "glissando-upload"
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="huge.png"\r\n'
            "Content-Type: image/png\r\n\r\n"
        ).encode()
        + (files / "huge.png").read_bytes()
        + f"\r\n--{boundary}--\r\n".encode()
    )
    request = urllib.request.Request(
        app.local_url + "gradio_api/upload",
        data=body,
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    with pytest.raises(urllib.error.HTTPError) as error:
        urllib.request.urlopen(request, timeout=30)
    assert error.value.code == 413 and "maximum allowed size" in error.value.read().decode()
    with pytest.raises(ValueError, match="exceeds the maximum file size"):  # the client's check
        _run(api, files / "huge.png")
    _served_ok(api, files)
