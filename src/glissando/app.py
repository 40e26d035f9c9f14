"""A local web app (Gradio, extra ``[app]``): upload an image, give the objects, see the result.

``glissando app WEIGHTS`` serves one page on ``http://127.0.0.1:7860`` (loopback only unless
``--host`` says otherwise). It takes the path of ``glissando predict`` for a photo: the user uploads
an image and gives the objects by a mask image (0 = background, each other value one object, as
``glissando predict --mask``) or by boxes, one ``x0 y0 x1 y1`` per line (or separated by ``;``),
typed or drawn by clicking two opposite corners on the image (each two clicks add a box). The
intrinsics are prefilled from the photo as ``glissando predict`` takes them without
``--intrinsics`` (its EXIF, else a field-of-view guess:
:func:`glissando.predict_camera.photo_intrinsics`), with where they came from shown beside them;
edited values are used as given. The category is optional where the model has a category head
(left to the model, the table says "predicted"); a model trained on masked crops gets a GrabCut
mask from each box, or the box itself with the box-mask option ``none`` (``--box-mask``). **Run**
shows the overlay, the masks used, the rotatable 3-D result in the camera frame and the pose
table, and offers the files ``glissando predict --html`` writes (PLY clouds, ``pose.json``,
``predictions.json``, overlays, masks, ``page.html``) for download.

Limits: uploads above ``max_file_size_mb`` are refused by the server (HTTP 413, shown by the
page), and images with a side above ``max_side`` pixels by :func:`run_prediction`. Every bad
input (no image, a malformed or misplaced box, named by its number, a mask of the wrong size,
incomplete intrinsics, a missing category, ...) is shown as a message naming what is wrong,
never as a trace.

:func:`run_prediction` is the app's work without the web page (it is what the page calls), so
that it can be tested and scripted; :func:`build_app` builds the Gradio ``Blocks``;
:func:`serve` launches it.
"""

from __future__ import annotations

import re
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from glissando.errors import UserError
from glissando.predict_masks import BOX_MASK_METHODS, DEFAULT_BOX_MASK

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "AppResult",
    "parse_box",
    "parse_boxes",
    "photo_camera",
    "run_prediction",
    "build_app",
    "serve",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7860
#: Largest upload the server accepts (megabytes) and largest image side (pixels), by default.
DEFAULT_MAX_FILE_SIZE_MB = 20
DEFAULT_MAX_SIDE = 4096
#: The category choice that gives no category: the model's head predicts it where it has one.
NO_CATEGORY = "predicted by the model"
NO_CATEGORY_ECHO = "none"
_INTRINSICS_NAMES = ("fx", "fy", "cx", "cy")


def parse_box(text: str, name: str = "box") -> list[float]:
    """``"x0 y0 x1 y1"`` (spaces or commas) -> 4 floats, pixel-edge coordinates; errors begin
    with ``name``."""
    parts = [p for p in str(text).replace(",", " ").split() if p]
    try:
        values = [float(p) for p in parts]
    except ValueError as err:
        raise UserError(f"{name}: expected 4 numbers 'x0 y0 x1 y1', got {text!r}") from err
    if len(values) != 4:
        hint = " (one box per line, or boxes separated by ';')" if len(values) > 4 else ""
        raise UserError(
            f"{name}: expected 4 numbers 'x0 y0 x1 y1', got {len(values)} in {text!r}{hint}"
        )
    return values


def parse_boxes(text: str | None) -> list[list[float]]:
    """The box field: one ``x0 y0 x1 y1`` per line, or boxes separated by ``;`` (blank ones
    skipped) -> a list of 4-float boxes in order; errors name the box by its number, from 1."""
    pieces = [p.strip() for p in re.split(r"[;\n]", str(text or ""))]
    return [parse_box(piece, f"box {k}") for k, piece in enumerate(filter(None, pieces), 1)]


def _box_names(boxes: list[list[float]]) -> list[str]:
    """How errors name the boxes of the field: ``box 2 (x0 y0 x1 y1)``, numbered from 1."""
    return [f"box {k} ({' '.join(f'{v:g}' for v in box)})" for k, box in enumerate(boxes, 1)]


def photo_camera(image_path: str | Path, intrinsics=None):
    """The run's :class:`glissando.predict_camera.CameraIntrinsics`: ``intrinsics``
    ``(fx, fy, cx, cy)`` as given (``source == "given"``); None or all four None: what
    ``glissando predict`` takes without ``--intrinsics``, the photo's EXIF, else the field-of-view
    guess (:func:`glissando.predict_camera.photo_intrinsics`, the same function); some of them
    None: a ``UserError`` naming the empty ones."""
    from glissando.predict_camera import DEFAULT_FOV_DEG, CameraIntrinsics, photo_intrinsics
    from glissando.predict_inputs import check_intrinsics

    if intrinsics is None or all(v is None for v in intrinsics):
        # No warning: the source ("guess: ...") is shown in the summary and on the page.
        return photo_intrinsics(image_path, warn=False)
    empty = [n for n, v in zip(_INTRINSICS_NAMES, intrinsics) if v is None]
    if empty:
        raise UserError(
            f"intrinsics: {', '.join(empty)} empty: give all four of fx, fy, cx, cy (pixels), or "
            f"clear all four to take the photo's (EXIF, else a {DEFAULT_FOV_DEG:g} deg horizontal "
            "field of view)"
        )
    K = check_intrinsics([float(v) for v in intrinsics], "intrinsics (fx, fy, cx, cy)")
    return CameraIntrinsics(K, "given")


def box_from_clicks(first: tuple[int, int], second: tuple[int, int]) -> list[float]:
    """The pixel-edge box spanning two clicked pixels (integer ``(u, v)`` centres) and all
    pixels between them."""
    (u0, v0), (u1, v1) = first, second
    return [min(u0, u1) - 0.5, min(v0, v1) - 0.5, max(u0, u1) + 0.5, max(v0, v1) + 0.5]


@dataclass
class AppResult:
    """What one run shows: the overlay, the masks used (each object's mask tinted over the
    image, its box outlined), the 3-D figure, the pose table, the files to download (in
    ``folder``), a summary (Markdown: the objects, the intrinsics and their source, each object's
    category and mask source), where the intrinsics came from (``intrinsics_source``, as
    ``pose.json``'s ``K_source``), and the predictions themselves."""

    overlay: np.ndarray
    masks: np.ndarray
    figure: Any
    table_html: str
    files: list[Path]
    folder: Path
    summary: str
    predictions: list
    intrinsics_source: str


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
    intrinsics: tuple[float | None, float | None, float | None, float | None] | None,
    out_root: str | Path,
    *,
    mask_path: str | Path | None = None,
    box: str | None = None,
    category: str | None = None,
    box_mask: str = DEFAULT_BOX_MASK,
    max_side: int = DEFAULT_MAX_SIDE,
) -> AppResult:
    """Run the model on one uploaded image and write the files ``glissando predict --html``
    writes, in a new folder under ``out_root``.

    Args:
        predictor: a :class:`glissando.Predictor`.
        image_path: the uploaded image file (None: nothing uploaded).
        intrinsics: ``(fx, fy, cx, cy)`` in pixels, used as given; None or all four None: the
            photo's, as ``glissando predict`` without ``--intrinsics`` (:func:`photo_camera`).
        out_root: folder that receives one sub-folder per run.
        mask_path: mask image (0 = background, each other value one object), or None.
        box: the objects' pixel-edge boxes, one ``x0 y0 x1 y1`` per line or separated by ``;``
            (:func:`parse_boxes`), or None / empty.
        category: the objects' category (a model category name), or None / empty: the model's
            category head predicts it where it has one.
        box_mask: how a model trained on masked crops gets a mask from each box
            (:data:`glissando.predict_masks.BOX_MASK_METHODS`, as ``glissando predict
            --box-mask``).
        max_side: largest accepted image side in pixels.

    Raises:
        UserError: for every bad input, with a message naming it (a box by its number).
    """
    from PIL import Image

    from glissando.commands.predict import describe_object, write_outputs
    from glissando.pages import camera_scene_figure, object_table_html
    from glissando.predict_inputs import load_image
    from glissando.predict_io import check_boxes, masks_from_label_image
    from glissando.predict_masks import check_box_mask_method

    if image_path is None or str(image_path) == "":
        raise UserError("no image: upload an image first")
    image_path = Path(image_path)
    width, height = _image_size(image_path, max_side)
    camera = photo_camera(image_path, intrinsics)
    box_mask = check_box_mask_method(box_mask, "box mask")
    box = (box or "").strip()
    has_mask = mask_path is not None and str(mask_path) != ""
    if has_mask and box:
        raise UserError("give the objects by a mask or by boxes, not both (clear one of them)")
    if not has_mask and not box:
        raise UserError("no object: upload a mask image, or type or draw a box on the image")
    objects: dict[str, Any]
    boxes = None
    if has_mask:
        objects = dict(masks=masks_from_label_image(Path(mask_path), (height, width)))
    else:
        boxes = parse_boxes(box)
        if not boxes:
            raise UserError("no object: the box field holds no box (x0 y0 x1 y1 per line)")
        # The checks the Predictor makes (inside the image, at least a pixel each way), with the
        # boxes named as the user numbers them.
        boxes = check_boxes(boxes, (height, width), names=_box_names(boxes))
        objects = dict(boxes=boxes)
    count = len(next(iter(objects.values())))
    categories = [category] * count if category else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pixels = load_image(image_path)  # an EXIF orientation warning is shown as a note
        start = time.perf_counter()
        predictions = predictor.predict(
            pixels, camera.K, **objects, categories=categories, box_mask=box_mask
        )
        seconds = time.perf_counter() - start
    folder = Path(out_root) / uuid.uuid4().hex[:12] / image_path.stem
    write_outputs(
        image_path, pixels, camera.K, predictions, folder, False, html=True, K_source=camera.source
    )
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    overlay = np.asarray(Image.open(folder / "overlay.png").convert("RGB"))
    intrinsics_line = f"intrinsics: {camera.describe()}"
    if camera.source.startswith("guess"):
        intrinsics_line += (
            "; a guess: metric depth and size scale with the focal length, so give the camera's "
            "intrinsics when known"
        )
    lines = [intrinsics_line, *map(describe_object, predictions)]
    lines += [f"note: {w.message}" for w in caught if issubclass(w.category, UserWarning)]
    summary = f"{len(predictions)} object(s) in {seconds:.2f} s (model), {width}x{height} image.\n"
    summary += "".join(f"\n- {_markdown_text(line)}" for line in lines)
    return AppResult(
        overlay=overlay,
        masks=_masks_image(pixels, predictions, boxes),
        figure=camera_scene_figure(camera.K, (height, width), predictions),
        table_html=object_table_html(predictions),
        files=files,
        folder=folder,
        summary=summary,
        predictions=predictions,
        intrinsics_source=camera.source,
    )


def _markdown_text(text: str) -> str:
    """``text`` shown literally in Markdown (file names hold ``_`` and ``*``)."""
    return re.sub(r"([\\`*_\[\]<>#|~])", r"\\\1", str(text))


def _masks_image(pixels: np.ndarray, predictions: list, boxes) -> np.ndarray:
    """The image with each object's mask used tinted in its colour (a GrabCut mask, a given
    mask, or the box itself where the crop kept the background) and the box outlined: the user's
    box where the objects came from boxes, else the mask's box."""
    from glissando.predict_masks import filled_box_mask
    from glissando.viz import draw_masks

    height, width = pixels.shape[:2]
    image_u8 = np.round(pixels * 255.0).astype(np.uint8)
    masks = [
        p.mask if p.mask is not None else filled_box_mask(p.object_box, width, height)
        for p in predictions
    ]
    outlines = boxes if boxes is not None else [p.object_box for p in predictions]
    return draw_masks(image_u8, masks, outlines)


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


def _intrinsics_note(source: str) -> str:
    """The line under the intrinsics fields: where the prefilled values came from."""
    if source.startswith("exif"):
        where = f"from the photo's EXIF ({source[len('exif: ') :]})"
    else:
        where = f"a guess ({source[len('guess: ') :]}): type the camera's when known"
    return (
        f"Intrinsics {_markdown_text(where)}. Edited values are used as given; cleared, the "
        "photo's are taken again."
    )


def _same_values(values, prefilled) -> bool:
    """True when the four fields still hold the values prefilled from the photo."""
    if prefilled is None or any(v is None for v in values):
        return False
    return bool(np.allclose(np.asarray(values, float), np.asarray(prefilled, float), rtol=1e-9))


def _append_box(text: str | None, line: str) -> str:
    """The box field with ``line`` added as a new last line."""
    text = (text or "").rstrip()
    return f"{text}\n{line}" if text else line


def box_click(first, text: str | None, point: tuple[int, int]) -> tuple[Any, str]:
    """A click on the image at pixel ``point``: ``(state, box field)`` after it. Two clicks add a
    box on a new line of the field, after the boxes already there: the first click (``first``
    None) adds the clicked pixel's box and remembers the corner, the second replaces that line by
    the box spanning both corners (:func:`box_from_clicks`)."""
    if first is None:
        line = " ".join(f"{v:g}" for v in box_from_clicks(point, point))
        return (tuple(point), line), _append_box(text, line)
    corner, provisional = first
    line = " ".join(f"{v:g}" for v in box_from_clicks(tuple(corner), point))
    lines = (text or "").rstrip().split("\n")
    if lines[-1].strip() == provisional:  # the first click's line, not edited since
        return None, "\n".join([*lines[:-1], line])
    return None, _append_box(text, line)


def build_app(
    predictor,
    out_root: str | Path,
    *,
    max_side: int = DEFAULT_MAX_SIDE,
    title: str = "Glissando: pose, size and shape from one image",
):
    """The Gradio ``Blocks`` of the app (not launched: see :func:`serve`).

    Element ids for scripts and tests: ``image-input``, ``mask-input``, ``box-input``, ``fx``,
    ``fy``, ``cx``, ``cy``, ``intrinsics-source``, ``category-input``, ``box-mask-input``,
    ``run``, ``overlay-output``, ``masks-output``, ``scene-output``, ``table-output``,
    ``files-output``, ``summary-output``.
    """
    from glissando.predict_camera import DEFAULT_FOV_DEG

    gr = _import_gradio()
    out_root = Path(out_root)
    needs_category = bool(predictor.config.category_input)
    predicts_category = bool(predictor.predicts_category)
    categories = list(predictor.categories)
    # The first choice gives no category: the model's head predicts it, or (a model that only
    # echoes categories) none. A Radio cannot be unselected, so "none" is a choice of its own.
    if predicts_category:
        category_choices, category_value = [NO_CATEGORY, *categories], NO_CATEGORY
        category_label = "category (optional: the model predicts it)"
    elif needs_category:
        category_choices, category_value = categories, None
        category_label = "category (required by this model)"
    else:
        category_choices, category_value = [NO_CATEGORY_ECHO, *categories], NO_CATEGORY_ECHO
        category_label = "category (optional; echoed in the results)"

    def on_image(path):
        # The fields are prefilled rather than left empty, so that the user sees the K the run
        # will use, and where it came from, before running, and can correct one value of it.
        # They are filled by photo_camera, the rule of `glissando predict` without
        # --intrinsics (EXIF, else the field-of-view guess); unchanged, they keep that source.
        if not path:
            return None, None, None, None, "", "", None, None
        try:
            _image_size(Path(path), max_side)
            camera = photo_camera(path)
        except UserError as err:
            raise gr.Error(str(err), print_exception=False) from None
        K = camera.K
        # Shown to 3 decimals; left so, the run takes the photo's exact K (on_run).
        values = tuple(round(float(v), 3) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        return (*values, _intrinsics_note(camera.source), "", None, values)

    def on_click(first, text, evt):
        return box_click(first, text, (int(evt.index[0]), int(evt.index[1])))

    # Gradio passes the click to the parameter annotated SelectData; with postponed annotations
    # it cannot resolve a local name, so the class itself is set.
    on_click.__annotations__["evt"] = gr.SelectData

    def on_run(image_path, fx, fy, cx, cy, mask_path, box, category, box_mask, prefilled):
        values = (fx, fy, cx, cy)
        # Fields as prefilled: the photo's intrinsics with their source, not "given".
        intrinsics = None if _same_values(values, prefilled) else values
        if category in (NO_CATEGORY, NO_CATEGORY_ECHO, ""):
            category = None
        try:
            result = run_prediction(
                predictor,
                image_path,
                intrinsics,
                out_root,
                mask_path=mask_path,
                box=box,
                category=category,
                box_mask=box_mask or DEFAULT_BOX_MASK,
                max_side=max_side,
            )
        except UserError as err:
            raise gr.Error(str(err), print_exception=False) from None
        files = [str(p) for p in result.files]
        return result.overlay, result.figure, result.table_html, files, result.summary, result.masks

    with gr.Blocks(title=title, analytics_enabled=False) as app:
        gr.Markdown(
            f"## {title}\n"
            "Upload an image and give the objects by **boxes** (one `x0 y0 x1 y1` per line in "
            "pixel-edge coordinates, or click two opposite corners on the image: each two clicks "
            "add a box) or by a **mask** image (0 = background, each other value one object), "
            "then **Run**. As `glissando predict` does: the intrinsics are prefilled from the "
            f"photo's EXIF, else a {DEFAULT_FOV_DEG:g} degree horizontal field-of-view guess "
            "(the line under them says which; type the camera's when known); the category may "
            "be left to the model's category head (the table then says *predicted*); a model "
            "trained on masked crops gets a GrabCut mask from each box (**masks used** shows it; "
            "*none* keeps the box's background)."
        )
        corner = gr.State(None)
        prefilled = gr.State(None)
        with gr.Row():
            with gr.Column():
                image = gr.Image(
                    label="image (click two corners to add a box)",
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
                intrinsics_source = gr.Markdown(elem_id="intrinsics-source")
                box = gr.Textbox(
                    label="boxes: x0 y0 x1 y1 per line (pixel edges; or click two corners on the "
                    "image)",
                    lines=3,
                    elem_id="box-input",
                )
                mask = gr.File(
                    label="mask image (instead of boxes; 0 = background)",
                    file_types=["image"],
                    type="filepath",
                    elem_id="mask-input",
                )
                category = gr.Radio(
                    choices=category_choices,
                    value=category_value,
                    label=category_label,
                    elem_id="category-input",
                    visible=bool(categories),
                )
                # As --box-mask; shown only where it matters (a model trained on unmasked crops
                # never masks them).
                box_mask = gr.Radio(
                    choices=list(BOX_MASK_METHODS),
                    value=DEFAULT_BOX_MASK,
                    label="mask from each box: grabcut segments the object, none keeps the "
                    "background (this model was trained on masked crops)",
                    elem_id="box-mask-input",
                    visible=bool(predictor.config.input_masked),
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
                masks = gr.Image(
                    label="masks used (one colour per object, in table order; boxes outlined)",
                    type="numpy",
                    format="png",
                    height=380,
                    elem_id="masks-output",
                )
                scene = gr.Plot(label="3-D result (camera frame, metres)", elem_id="scene-output")
        table = gr.HTML(elem_id="table-output")
        files = gr.File(label="downloads", file_count="multiple", elem_id="files-output")

        image.change(
            on_image,
            inputs=image,
            outputs=[fx, fy, cx, cy, intrinsics_source, box, corner, prefilled],
        )
        # Every click counts, in order: Gradio's default drops a click made while the one before
        # is answered, so a quick second corner was lost. (Clicks queue one at a time, their own
        # queue, apart from the runs; the state is the server's, so the second reads the first's.)
        image.select(on_click, inputs=[corner, box], outputs=[corner, box], trigger_mode="multiple")
        run.click(
            on_run,
            inputs=[image, fx, fy, cx, cy, mask, box, category, box_mask, prefilled],
            outputs=[overlay, scene, table, files, summary, masks],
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
