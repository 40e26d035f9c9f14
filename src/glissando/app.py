"""A local web app (Gradio, extra ``[app]``): upload an image, give the object, see the result.

``glissando app WEIGHTS`` serves one page on ``http://127.0.0.1:7860`` (loopback only unless
``--host`` says otherwise). The user uploads an image; the intrinsics are prefilled from its size
(:func:`default_intrinsics`) and can be edited; the object is given by a mask image (0 =
background, each other value one object, as ``glissando predict --mask``) or by a box, typed or
drawn by clicking two opposite corners on the image; a category is chosen where the model takes
one (``category_input``). **Run** shows the overlay, the rotatable 3-D result in the camera frame
and the pose table, and offers the files ``glissando predict --html`` writes (PLY clouds,
``pose.json``, ``predictions.json``, overlays, ``page.html``) for download.

Limits: uploads above ``max_file_size_mb`` are refused by the server (HTTP 413, shown by the
page), and images with a side above ``max_side`` pixels by :func:`run_prediction`. Every bad
input (no image, a malformed box, a mask of the wrong size, a missing category, ...) is shown
as a message naming what is wrong, never as a trace.

:func:`run_prediction` is the app's work without the web page (it is what the page calls), so
that it can be tested and scripted; :func:`build_app` builds the Gradio ``Blocks``;
:func:`serve` launches it.
"""

from __future__ import annotations

import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from glissando.errors import UserError

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "AppResult",
    "default_intrinsics",
    "parse_box",
    "run_prediction",
    "build_app",
    "serve",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7860
#: Largest upload the server accepts (megabytes) and largest image side (pixels), by default.
DEFAULT_MAX_FILE_SIZE_MB = 20
DEFAULT_MAX_SIDE = 4096
#: Focal length of NOCS CAMERA (577.5 px for 640 px wide images: a 58 degree horizontal field
#: of view), the app's guess for images of unknown intrinsics, scaled to the image width.
DEFAULT_FOCAL_PER_WIDTH = 577.5 / 640.0


def default_intrinsics(width: int, height: int) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` prefilled for a ``width x height`` image: the principal point at the
    image centre, ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integers), and square pixels
    with NOCS CAMERA's horizontal field of view, ``fx = fy = 577.5 W / 640``. A guess: give the
    real intrinsics when they are known (metric translation and size scale with ``f``)."""
    focal = DEFAULT_FOCAL_PER_WIDTH * float(width)
    return focal, focal, (width - 1) / 2.0, (height - 1) / 2.0


def parse_box(text: str) -> list[float]:
    """``"x0 y0 x1 y1"`` (spaces or commas) -> 4 floats, pixel-edge coordinates."""
    parts = [p for p in str(text).replace(",", " ").split() if p]
    try:
        values = [float(p) for p in parts]
    except ValueError as err:
        raise UserError(f"box: expected 4 numbers 'x0 y0 x1 y1', got {text!r}") from err
    if len(values) != 4:
        raise UserError(f"box: expected 4 numbers 'x0 y0 x1 y1', got {len(values)} in {text!r}")
    return values


def box_from_clicks(first: tuple[int, int], second: tuple[int, int]) -> list[float]:
    """The pixel-edge box spanning two clicked pixels (integer ``(u, v)`` centres) and all
    pixels between them."""
    (u0, v0), (u1, v1) = first, second
    return [min(u0, u1) - 0.5, min(v0, v1) - 0.5, max(u0, u1) + 0.5, max(v0, v1) + 0.5]


@dataclass
class AppResult:
    """What one run shows: the overlay, the 3-D figure, the pose table, the files to download
    (in ``folder``), a one-line summary, and the predictions themselves."""

    overlay: np.ndarray
    figure: Any
    table_html: str
    files: list[Path]
    folder: Path
    summary: str
    predictions: list


def _image_size(path: Path, max_side: int) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as image:
            width, height = image.size
    except Image.DecompressionBombError as err:
        raise UserError(f"{path.name}: image is too large ({err})") from err
    except (OSError, SyntaxError, ValueError) as err:
        raise UserError(f"{path.name}: cannot read image ({err})") from err
    if max(width, height) > max_side:
        raise UserError(
            f"{path.name}: image is {width}x{height} pixels; this app accepts at most "
            f"{max_side} pixels per side (glissando app --max-side)"
        )
    return width, height


def run_prediction(
    predictor,
    image_path: str | Path | None,
    intrinsics: tuple[float, float, float, float] | None,
    out_root: str | Path,
    *,
    mask_path: str | Path | None = None,
    box: str | None = None,
    category: str | None = None,
    max_side: int = DEFAULT_MAX_SIDE,
) -> AppResult:
    """Run the model on one uploaded image and write the files ``glissando predict --html``
    writes, in a new folder under ``out_root``.

    Args:
        predictor: a :class:`glissando.Predictor`.
        image_path: the uploaded image file (None: nothing uploaded).
        intrinsics: ``(fx, fy, cx, cy)`` in pixels; None or empty values:
            :func:`default_intrinsics`.
        out_root: folder that receives one sub-folder per run.
        mask_path: mask image (0 = background, each other value one object), or None.
        box: ``"x0 y0 x1 y1"`` pixel-edge box of one object, or None / empty.
        category: the objects' category (a model category name), or None / empty.
        max_side: largest accepted image side in pixels.

    Raises:
        UserError: for every bad input, with a message naming it.
    """
    from PIL import Image

    from glissando.commands.predict import write_outputs
    from glissando.pages import camera_scene_figure, object_table_html
    from glissando.predict_inputs import check_intrinsics, load_image
    from glissando.predict_io import masks_from_label_image

    if image_path is None or str(image_path) == "":
        raise UserError("no image: upload an image first")
    image_path = Path(image_path)
    width, height = _image_size(image_path, max_side)
    if intrinsics is None or any(v is None for v in intrinsics):
        intrinsics = default_intrinsics(width, height)
    K = check_intrinsics([float(v) for v in intrinsics], "intrinsics (fx, fy, cx, cy)")
    box = (box or "").strip()
    has_mask = mask_path is not None and str(mask_path) != ""
    if has_mask and box:
        raise UserError("give the object by a mask or by a box, not both (clear one of them)")
    if not has_mask and not box:
        raise UserError("no object: upload a mask image, or type or draw a box on the image")
    pixels = load_image(image_path)
    objects: dict[str, Any]
    if has_mask:
        objects = dict(masks=masks_from_label_image(Path(mask_path), (height, width)))
    else:
        objects = dict(boxes=[parse_box(box)])
    count = len(next(iter(objects.values())))
    categories = [category] * count if category else None
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        predictions = predictor.predict(pixels, K, **objects, categories=categories)
    seconds = time.perf_counter() - start
    folder = Path(out_root) / uuid.uuid4().hex[:12] / image_path.stem
    write_outputs(image_path, pixels, K, predictions, folder, binary=False, html=True)
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    overlay = np.asarray(Image.open(folder / "overlay.png").convert("RGB"))
    notes = "".join(f" Note: {w.message}" for w in caught if issubclass(w.category, UserWarning))
    summary = (
        f"{len(predictions)} object(s) in {seconds:.2f} s (model), {width}x{height} image, "
        f"K = ({K[0, 0]:.1f}, {K[1, 1]:.1f}, {K[0, 2]:.1f}, {K[1, 2]:.1f}).{notes}"
    )
    return AppResult(
        overlay=overlay,
        figure=camera_scene_figure(K, (height, width), predictions),
        table_html=object_table_html(predictions),
        files=files,
        folder=folder,
        summary=summary,
        predictions=predictions,
    )


def _name_unreadable_uploads(component, gr) -> None:
    """Make an image component's unreadable uploads a message naming the file: Gradio's own
    preprocessing (it opens the upload's header) fails with a generic "error" otherwise. (The
    instance's method is wrapped: a subclass of a Gradio component writes a ``.pyi`` file.)"""
    plain = component.preprocess

    def preprocess(payload):
        try:
            return plain(payload)
        except gr.Error:
            raise
        except Exception as err:  # noqa: BLE001 - any upload Pillow cannot open
            from PIL import Image

            shown = getattr(payload, "orig_name", None) or getattr(payload, "path", None)
            name = Path(str(shown or "the upload")).name
            reason = (
                f"a decompression bomb ({err})"
                if isinstance(err, Image.DecompressionBombError)
                else "not an image file, or a format Pillow cannot read"
            )
            raise gr.Error(f"{name}: cannot read image: {reason}", print_exception=False) from None

    component.preprocess = preprocess


def _import_gradio():
    try:
        import gradio
    except ImportError as err:
        raise UserError(
            "glissando app needs Gradio: pip install 'glissando[app]' (or pip install gradio)"
        ) from err
    return gradio


# Gradio maps a click on the input image to image pixels assuming the <img> is never drawn
# larger than the picture (scale capped at 1): keep small images at their natural size so that
# clicked corners land on the pixels under the pointer.
_APP_CSS = (
    "#image-input img { width: auto !important; height: auto !important; "
    "max-width: 100% !important; max-height: 100% !important; }"
)


def build_app(
    predictor,
    out_root: str | Path,
    *,
    max_side: int = DEFAULT_MAX_SIDE,
    title: str = "Glissando: pose, size and shape from one image",
):
    """The Gradio ``Blocks`` of the app (not launched: see :func:`serve`).

    Element ids for scripts and tests: ``image-input``, ``mask-input``, ``box-input``, ``fx``,
    ``fy``, ``cx``, ``cy``, ``category-input``, ``run``, ``overlay-output``, ``scene-output``,
    ``table-output``, ``files-output``, ``summary-output``.
    """
    gr = _import_gradio()
    out_root = Path(out_root)
    needs_category = bool(predictor.config.category_input)
    categories = list(predictor.categories)

    def on_image(path):
        if not path:
            return None, None, None, None, "", None
        try:
            width, height = _image_size(Path(path), max_side)
        except UserError as err:
            raise gr.Error(str(err), print_exception=False) from None
        return (*default_intrinsics(width, height), "", None)

    def on_click(first, evt):
        point = (int(evt.index[0]), int(evt.index[1]))
        if first is None:
            return point, " ".join(f"{v:g}" for v in box_from_clicks(point, point))
        return None, " ".join(f"{v:g}" for v in box_from_clicks(tuple(first), point))

    # Gradio passes the click to the parameter annotated SelectData; with postponed annotations
    # it cannot resolve a local name, so the class itself is set.
    on_click.__annotations__["evt"] = gr.SelectData

    def on_run(image_path, fx, fy, cx, cy, mask_path, box, category):
        try:
            result = run_prediction(
                predictor,
                image_path,
                (fx, fy, cx, cy),
                out_root,
                mask_path=mask_path,
                box=box,
                category=category,
                max_side=max_side,
            )
        except UserError as err:
            raise gr.Error(str(err), print_exception=False) from None
        files = [str(p) for p in result.files]
        return result.overlay, result.figure, result.table_html, files, result.summary

    with gr.Blocks(title=title, analytics_enabled=False) as app:
        gr.Markdown(
            f"## {title}\n"
            "Upload an image, check the intrinsics (prefilled from the image size: principal "
            "point at the centre, NOCS CAMERA's field of view), give the object by a **mask** "
            "(0 = background, each other value one object) or a **box** (type `x0 y0 x1 y1` in "
            "pixel-edge coordinates, or click two opposite corners on the image), then **Run**."
        )
        corner = gr.State(None)
        with gr.Row():
            with gr.Column():
                image = gr.Image(
                    label="image (click two corners to draw a box)",
                    type="filepath",
                    image_mode=None,
                    sources=["upload", "clipboard"],
                    height=380,
                    elem_id="image-input",
                )
                _name_unreadable_uploads(image, gr)
                with gr.Row():
                    fx = gr.Number(label="fx (px)", elem_id="fx")
                    fy = gr.Number(label="fy (px)", elem_id="fy")
                    cx = gr.Number(label="cx (px)", elem_id="cx")
                    cy = gr.Number(label="cy (px)", elem_id="cy")
                mask = gr.File(
                    label="mask image (optional; 0 = background)",
                    file_types=["image"],
                    type="filepath",
                    elem_id="mask-input",
                )
                box = gr.Textbox(
                    label="box x0 y0 x1 y1 (pixel edges; or click two corners on the image)",
                    elem_id="box-input",
                )
                category = gr.Radio(
                    choices=categories,
                    value=None,
                    label="category (required by this model)"
                    if needs_category
                    else "category (optional; echoed in the results)",
                    elem_id="category-input",
                    visible=bool(categories),
                )
                run = gr.Button("Run", variant="primary", elem_id="run")
            with gr.Column():
                summary = gr.Markdown(elem_id="summary-output")
                overlay = gr.Image(
                    label="overlay",
                    type="numpy",
                    format="png",
                    height=380,
                    elem_id="overlay-output",
                )
                scene = gr.Plot(label="3-D result (camera frame, metres)", elem_id="scene-output")
        table = gr.HTML(elem_id="table-output")
        files = gr.File(label="downloads", file_count="multiple", elem_id="files-output")

        image.change(on_image, inputs=image, outputs=[fx, fy, cx, cy, box, corner])
        image.select(on_click, inputs=corner, outputs=[corner, box])
        run.click(
            on_run,
            inputs=[image, fx, fy, cx, cy, mask, box, category],
            outputs=[overlay, scene, table, files, summary],
        )
    return app


def serve(
    predictor,
    out_root: str | Path,
    *,
    host: str = DEFAULT_HOST,
    port: int | None = DEFAULT_PORT,
    max_file_size_mb: float = DEFAULT_MAX_FILE_SIZE_MB,
    max_side: int = DEFAULT_MAX_SIDE,
    block: bool = True,
):
    """Build and launch the app on ``host:port`` (loopback by default; ``port`` None: the first
    free one from 7860). Returns the launched ``Blocks`` (its ``local_url``); with ``block``
    the call serves until interrupted."""
    gr = _import_gradio()
    if max_file_size_mb <= 0:
        raise UserError(f"--max-file-size-mb: must be positive, got {max_file_size_mb}")
    if max_side < 16:
        raise UserError(f"--max-side: must be at least 16 pixels, got {max_side}")
    app = build_app(predictor, out_root, max_side=max_side)
    app.queue(default_concurrency_limit=1)  # one model run at a time
    app.launch(
        server_name=host,
        server_port=port,
        max_file_size=int(max_file_size_mb * 1024 * 1024),
        prevent_thread_lock=not block,
        share=False,
        inbrowser=False,
        quiet=not block,
        footer_links=[],
        allowed_paths=[str(Path(out_root).resolve())],
        theme=gr.themes.Default(),
        css=_APP_CSS,
    )
    return app
