"""``glissando predict``: pose, size and shape of the objects in your own images.

Writes, per image ``<stem>`` and object ``k``, ``OUT/<stem>/object_<k>/`` with ``pose.json``,
``canonical.ply``, ``camera.ply`` and ``overlay.png`` (and ``mask.png`` where the mask was made
from the box), plus ``OUT/<stem>/predictions.json`` (every object), ``OUT/<stem>/overlay.png``
(all objects) and, with ``--html``, ``OUT/<stem>/page.html`` (:mod:`glissando.pages`). See
docs/inference.md.

A photo needs no more than a box: the intrinsics come from --intrinsics, else the photo's EXIF,
else a field-of-view guess (:mod:`glissando.predict_camera`); a model trained on masked crops gets
a GrabCut mask from the box (:mod:`glissando.predict_masks`); an object without --category gets
the model's predicted category where it has the category head. Each output says which.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from glissando.errors import UserError, write_crash_report
from glissando.predict_camera import DEFAULT_FOV_DEG
from glissando.predict_masks import BOX_MASK_METHODS, DEFAULT_BOX_MASK

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

HELP_EPILOG = """\
objects come from --box (pixel-edge x0 y0 x1 y1: the whole WxH image is -0.5 -0.5 W-0.5 H-0.5),
--mask (each value other than the background one object; background 0, or 255 in NOCS
_mask.png files, or --mask-background) or --detections (COCO-style JSON list of
{"bbox": [x, y, w, h], "category_id": ..., "segmentation": RLE or mask path}). With --images DIR,
each image <stem>.<ext> takes its objects from <stem>.json (detections) or <stem>_mask.png beside
it; images with neither are skipped and counted. One --intrinsics applies to every image.

without --intrinsics each image's come from its EXIF (FocalLengthIn35mmFilm, or FocalLength with
FocalPlaneXResolution), else from a horizontal field of view of --fov-deg (default 60 degrees):
metric depth and size scale with the focal length, so give --intrinsics when they are known.
pose.json names the intrinsics' source (K_source), the mask's (mask_source) and the category's
(category_source: given or predicted, with category_probability).
"""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "predict",
        help="predict 6D pose, metric size and 3D shape of objects in images",
        description=(
            "Run a trained Glissando-Net on full images: crop each object (from a box, a mask or "
            "a detection file), predict its canonical point cloud, rotation, translation (m) and "
            "scale (m), and write pose.json, canonical.ply, camera.ply and overlay.png per object."
        ),
        epilog=HELP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "model", metavar="MODEL", help="weights folder, training checkpoint (.ckpt) or .onnx"
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--image", type=Path, help="one image file")
    source.add_argument("--images", type=Path, metavar="DIR", help="a folder of images")
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument(
        "--intrinsics",
        nargs=4,
        type=float,
        metavar=("FX", "FY", "CX", "CY"),
        help="camera intrinsics in pixels (pixel centres at integers); default: from the image's "
        "EXIF, else --fov-deg",
    )
    camera.add_argument(
        "--fov-deg",
        type=float,
        metavar="DEG",
        help=f"horizontal field of view to assume when --intrinsics is not given (overrides the "
        f"EXIF; default: the EXIF focal length, else {DEFAULT_FOV_DEG:g})",
    )
    objects = parser.add_mutually_exclusive_group()
    objects.add_argument(
        "--mask",
        type=Path,
        help="label image for --image: each value other than the background one object",
    )
    parser.add_argument(
        "--mask-background",
        type=_mask_background,
        default=None,
        metavar="VALUE",
        help="label of the background in --mask / <stem>_mask.png (default: 0 if present, else "
        "255, the NOCS convention)",
    )
    objects.add_argument(
        "--box",
        nargs=4,
        type=float,
        metavar=("X0", "Y0", "X1", "Y1"),
        action="append",
        help="object box for --image, pixel-edge coordinates (repeat for several objects)",
    )
    objects.add_argument("--detections", type=Path, help="COCO-style detection JSON for --image")
    parser.add_argument(
        "--category",
        action="append",
        metavar="NAME",
        help="category of the --box / --mask objects (name or 1-based id; once for all, or once "
        "per object in order); default: the model's predicted category where it has a category "
        "head, else none",
    )
    parser.add_argument(
        "--box-mask",
        choices=BOX_MASK_METHODS,
        default=DEFAULT_BOX_MASK,
        help="for models trained on masked crops: how a --box (or a detection without a mask) "
        "gets its mask; grabcut segments the box, none keeps the background (default: "
        f"{DEFAULT_BOX_MASK})",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--backend",
        choices=("torch", "onnxruntime"),
        default=None,
        help="inference engine (default: onnxruntime for a .onnx MODEL, torch otherwise)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (torch backend)")
    parser.add_argument("--batch-size", type=int, default=16, help="crops per network call")
    parser.add_argument(
        "--crop-margin", type=float, default=None, help="relative crop margin (default: training's)"
    )
    parser.add_argument("--binary-ply", action="store_true", help="write binary PLY, not ASCII")
    parser.add_argument(
        "--html",
        action="store_true",
        help="also write OUT/<stem>/page.html: image overlay, 3-D view and pose table in one "
        "self-contained page (opens from disk, fetches nothing)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--quiet", action="store_true", help="no warnings (errors are still reported)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier prediction in OUT/<image stem>/ (default: refuse)",
    )
    parser.set_defaults(func=run)


def _given_categories(args, count: int) -> list:
    """--category values for ``count`` objects: one for all, or one per object (ids as ints)."""
    given = args.category or []
    if not given:
        return [None] * count
    if len(given) not in (1, count):
        raise UserError(f"--category: {len(given)} values for {count} objects (give 1 or {count})")
    values = [int(v) if v.isdigit() else v for v in given]
    return values * count if len(values) == 1 else values


def check_category_option(values: list[str] | None, categories: list[str]) -> None:
    """Refuse a --category that is not one of the model's ``categories`` (a name or a 1-based
    id), listing them; a model without a category list echoes any name."""
    if not values or not categories:
        return
    for value in values:
        if value.isdigit():
            if not 1 <= int(value) <= len(categories):
                raise UserError(
                    f"--category: id {value} is not one of this model's 1..{len(categories)} "
                    f"({', '.join(categories)})"
                )
        elif value not in categories:
            raise UserError(
                f"--category: {value!r} is not one of this model's categories "
                f"({', '.join(categories)}; or their 1-based ids)"
            )


def _check_categories_known(predictor, labels: list, image_path: Path) -> None:
    """A model that takes the category, and cannot predict it, needs one for every object."""
    if predictor.config.category_input and not predictor.predicts_category:
        if any(label is None for label in labels):
            raise UserError(
                f"{image_path}: this model takes each object's category as input and cannot "
                "predict it (its ONNX graph has no category_logits output; re-export it to "
                f"predict the category): give --category NAME (one of "
                f"{', '.join(predictor.categories)})"
            )


def _mask_background(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a label value 0..65535, got {text!r}")
    return value


def _objects_for_image(image_path: Path, image_hw, args, folder_mode: bool):
    """(boxes, masks or None, categories, scores) of one image's objects. Masks are returned
    when every object has one, so that models trained on masked crops get masked crops."""
    from glissando import geometry
    from glissando.predict_io import masks_from_label_image, read_detections

    def from_masks(masks):
        boxes = [geometry.mask_box(m) for m in masks]
        return boxes, masks, _given_categories(args, len(boxes)), [None] * len(boxes)

    if folder_mode:
        detections_path = image_path.with_suffix(".json")
        mask_path = image_path.with_name(f"{image_path.stem}_mask.png")
        if detections_path.is_file():
            detections = read_detections(detections_path, image_hw)
        elif mask_path.is_file():
            return from_masks(masks_from_label_image(mask_path, image_hw, args.mask_background))
        else:
            raise UserError(
                f"{image_path}: no {detections_path.name} or {mask_path.name} beside it"
            )
    elif args.detections is not None:
        detections = read_detections(args.detections, image_hw)
    elif args.mask is not None:
        return from_masks(masks_from_label_image(args.mask, image_hw, args.mask_background))
    elif args.box:
        boxes = [list(b) for b in args.box]
        return boxes, None, _given_categories(args, len(boxes)), [None] * len(boxes)
    else:
        raise UserError("--image needs one of --box, --mask or --detections")
    labels = [d.category if d.category is not None else d.category_id for d in detections]
    masks = [d.mask for d in detections]
    if not masks or any(m is None for m in masks):
        masks = None  # boxes for all (the Predictor warns if the model wants masked crops)
    return [d.box for d in detections], masks, labels, [d.score for d in detections]


def write_outputs(
    image_path: Path, pixels, K, predictions, out_dir: Path, binary, html=False, K_source="given"
):
    """Every output file of one image (module docstring); ``html``: also ``page.html``;
    ``K_source``: where ``K`` came from (:class:`glissando.predict_camera.CameraIntrinsics`),
    written into every ``pose.json`` and the page."""
    import json

    import numpy as np
    from PIL import Image

    from glissando.predict_io import write_ply
    from glissando.viz import draw_overlay, nocs_colors

    image_u8 = np.round(pixels * 255.0).astype(np.uint8)
    combined = image_u8
    summary = []
    for prediction in predictions:
        folder = out_dir / f"object_{prediction.index:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        pose = prediction.pose_dict()
        pose["image"] = str(image_path)
        pose["K"] = K.tolist()
        pose["K_source"] = K_source
        (folder / "pose.json").write_text(json.dumps(pose, indent=2) + "\n")
        colors = nocs_colors(prediction.points_canonical)
        write_ply(folder / "canonical.ply", prediction.points_canonical, colors, binary=binary)
        write_ply(folder / "camera.ply", prediction.points_camera, colors, binary=binary)
        args = (K, prediction.R, prediction.t, prediction.s, prediction.points_canonical)
        Image.fromarray(draw_overlay(image_u8, *args)).save(folder / "overlay.png")
        if prediction.mask_source == "grabcut":  # made here, so shown for checking
            Image.fromarray(prediction.mask.astype(np.uint8) * 255).save(folder / "mask.png")
        combined = draw_overlay(combined, *args)
        summary.append(pose)
    Image.fromarray(combined).save(out_dir / "overlay.png")
    (out_dir / "predictions.json").write_text(json.dumps(summary, indent=2) + "\n")
    if html:
        from glissando.pages import write_prediction_page

        write_prediction_page(
            out_dir / "page.html",
            image_u8,
            K,
            predictions,
            image_path.name,
            intrinsics_source=K_source,
        )


def _intrinsics(image_path: Path, args):
    """The image's :class:`glissando.predict_camera.CameraIntrinsics`: --intrinsics, else its
    EXIF, else the --fov-deg guess."""
    from glissando.predict_camera import CameraIntrinsics, photo_intrinsics
    from glissando.predict_inputs import check_intrinsics

    if args.intrinsics is not None:
        return CameraIntrinsics(check_intrinsics(args.intrinsics, "--intrinsics"), "given")
    return photo_intrinsics(image_path, args.fov_deg)


def describe_object(prediction) -> str:
    """One line per object for the command's output: category and its source, mask source."""
    if prediction.category is None and prediction.category_id is None:
        category = "no category"
    else:
        category = prediction.category or f"category id {prediction.category_id}"
    if prediction.category_source == "predicted":
        category += f" (predicted, p={prediction.category_probability:.2f})"
    mask = {"given": "given mask", "grabcut": "mask by grabcut from the box"}.get(
        prediction.mask_source, "no mask (box crop)"
    )
    return f"object {prediction.index:02d}: {category}; {mask}"


def _predict_one(predictor, image_path: Path, args, folder_mode: bool, out_root: Path) -> list:
    """Predict one image's objects and write its files; returns the lines that describe them."""
    from glissando.outputs import staged_dir
    from glissando.predict_inputs import load_image

    pixels = load_image(image_path)
    camera = _intrinsics(image_path, args)
    boxes, masks, labels, scores = _objects_for_image(
        image_path, pixels.shape[:2], args, folder_mode
    )
    if not boxes:
        raise UserError(f"{image_path}: no objects (the detection list is empty)")
    _check_categories_known(predictor, labels, image_path)
    # Masks when every object has one: the crops are then masked for models trained on masked
    # crops (config input_masked), and the boxes are the masks' boxes either way.
    objects = dict(masks=masks) if masks is not None else dict(boxes=boxes)
    predictions = predictor.predict(
        pixels, camera.K, **objects, categories=labels, scores=scores, box_mask=args.box_mask
    )
    # All of an image's files appear at once, replacing an earlier prediction only as a whole.
    with staged_dir(out_root / image_path.stem, "--out", overwrite=args.overwrite) as staging:
        write_outputs(
            image_path,
            pixels,
            camera.K,
            predictions,
            staging,
            args.binary_ply,
            args.html,
            K_source=camera.source,
        )
    return [f"intrinsics: {camera.describe()}", *map(describe_object, predictions)]


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from glissando.devices import resolve_device
    from glissando.outputs import check_fresh, output_dir
    from glissando.predict import DEFAULT_CROP_MARGIN, Predictor
    from glissando.predict_camera import check_fov_deg
    from glissando.predict_inputs import check_intrinsics

    if args.intrinsics is not None:
        check_intrinsics(args.intrinsics, "--intrinsics")
    if args.fov_deg is not None:
        check_fov_deg(args.fov_deg, "--fov-deg")
    if args.batch_size <= 0:
        raise UserError(f"--batch-size: must be positive, got {args.batch_size}")
    folder_mode = args.images is not None
    if folder_mode and (args.mask or args.box or args.detections):
        raise UserError(
            "--images: objects come from <stem>.json or <stem>_mask.png beside each image; "
            "--mask, --box and --detections apply to --image only"
        )
    if folder_mode:
        if not args.images.is_dir():
            raise UserError(f"--images: {args.images} is not a folder")
        images = sorted(
            p
            for p in args.images.iterdir()
            if p.suffix.lower() in IMAGE_SUFFIXES and not p.stem.endswith("_mask")
        )
        if not images:
            raise UserError(
                f"--images: no image files ({', '.join(IMAGE_SUFFIXES)}) in {args.images}"
            )
    else:
        images = [args.image]
    # Refuse before any work: an output folder of an earlier run, or a --out that cannot be one.
    output_dir(args.out, "--out")
    for image_path in images:
        check_fresh(args.out / image_path.stem, "--out", args.overwrite)
    device = resolve_device(args.device, "--device")
    engine = {} if args.backend is None else {"backend": args.backend}
    predictor = Predictor.from_pretrained(
        args.model,
        **engine,
        device=device,
        batch_size=args.batch_size,
        crop_margin=DEFAULT_CROP_MARGIN if args.crop_margin is None else args.crop_margin,
    )
    check_category_option(args.category, predictor.categories)
    if not folder_mode:
        lines = _predict_one(predictor, images[0], args, False, args.out)
        print(f"{images[0]}: {len(lines) - 1} object(s) -> {args.out / images[0].stem}")
        print("\n".join(f"  {line}" for line in lines))
        return 0
    failures: list[str] = []
    internal_errors = 0
    total = 0
    bar = tqdm(images, desc="predict", unit="img", disable=args.no_progress or None)
    for image_path in bar:
        # One bad image never ends the run: its error is reported, counted, and the rest go on.
        try:
            total += len(_predict_one(predictor, image_path, args, True, args.out)) - 1
        except UserError as err:
            failures.append(str(err))
            bar.write(f"skipped: {err}", file=sys.stderr)
        except Exception as err:  # noqa: BLE001 - a bug on one image; the trace goes to a file
            if args.debug:
                raise
            internal_errors += 1
            where = write_crash_report("predict", None)
            failures.append(f"{image_path}: internal error {type(err).__name__}: {err}")
            bar.write(f"skipped: {failures[-1]} (trace in {where})", file=sys.stderr)
    print(
        f"{len(images) - len(failures)} of {len(images)} image(s), {total} object(s) -> {args.out}"
    )
    if failures:
        print(f"{len(failures)} image(s) skipped (see messages above)", file=sys.stderr)
        return 1 if internal_errors else 2
    return 0
