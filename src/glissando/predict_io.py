"""The file formats around inference: COCO run-length-encoded masks, COCO-style detection files,
label images (one object per nonzero value), mask files, and PLY point clouds
(docs/inference.md). Every reader names the file and what is wrong in a ``UserError``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from glissando.errors import UserError

#: A user box may overhang the image by this many pixels (detectors often report the corner
#: convention, where the image spans [0, W]); the box is then clipped to the image.
BOX_TOLERANCE_PX = 0.5
#: Smallest box side accepted, in pixels: a box narrower than one pixel holds no object to see,
#: and the crop-invariant depth of a sub-pixel crop puts the object metres to kilometres away.
MIN_BOX_SIDE_PX = 1.0


#: Largest image or mask accepted, in pixels (about 8K x 6K). Checked from the file's header
#: before decoding, so a decompression bomb (a small file that decodes to gigabytes) is refused
#: in microseconds with a message instead of exhausting memory or raising Pillow's own error.
MAX_IMAGE_PIXELS = 50_000_000


def check_image_size(size_wh, source: str) -> None:
    """Refuse an image of ``size_wh = (W, H)`` that is empty or above `MAX_IMAGE_PIXELS`."""
    width, height = (int(v) for v in size_wh)
    if width < 1 or height < 1:
        raise UserError(f"{source}: the image is empty ({width} x {height} pixels)")
    if width * height > MAX_IMAGE_PIXELS:
        raise UserError(
            f"{source}: {width} x {height} pixels ({width * height / 1e6:.0f} MP) is above the "
            f"{MAX_IMAGE_PIXELS / 1e6:.0f} MP limit; downscale the image (and its intrinsics)"
        )


@contextlib.contextmanager
def open_image_file(path: Path, what: str):
    """The image file at ``path`` opened with Pillow, its size checked from the header
    (`check_image_size`) before decoding and decoded in full, so a truncated file fails here,
    not later. Yields the ``PIL.Image``, closed when the block ends.

    Args:
        path: the image file (any format Pillow reads).
        what: what error messages call the file (``"image"``, ``"mask"``).

    Raises:
        UserError: the file is missing, too large or cannot be decoded, or the block raises
            ``OSError`` / ``ValueError`` on it; the message names the file.
    """
    from PIL import Image

    if not path.is_file():
        raise UserError(f"{path}: {what} file not found")
    try:
        with warnings.catch_warnings():
            # Pillow's own bomb warning: check_image_size gives the message instead.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            pil = Image.open(path)
        with pil:
            check_image_size(pil.size, str(path))  # from the header, before decoding
            pil.load()  # decodes now: a truncated file fails here, not later
            yield pil
    except UserError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise UserError(f"{path}: cannot read {what} ({err})") from err


def read_mask_file(path: str | Path) -> np.ndarray:
    """A mask image as a 2-D array: grey or label values as stored (also grey stored as RGB(A),
    and NOCS CAMERA's RGBA masks, ids in R); another RGB(A) mask becomes 0/1 (any non-black
    colour is the object). Errors name the file."""
    path = Path(path)
    with open_image_file(path, "mask") as pil:
        array = np.asarray(pil)
    if array.ndim == 3:
        rgb = array[:, :, :3]
        red, green, blue = rgb[:, :, 0], rgb[:, :, 1], rgb[:, :, 2]
        if (red == green).all() and (red == blue).all():
            return red  # grey values stored as RGB(A)
        if is_nocs_camera_mask(rgb):
            return red  # NOCS CAMERA: ids in R, background 255 (docs/formats.md)
        array = rgb.any(axis=2).astype(np.uint8)
    return array


def is_nocs_camera_mask(rgb: np.ndarray) -> bool:
    """True for a NOCS CAMERA ``_mask.png`` as RGB ``(H, W, 3)`` uint8: the instance id in R, and
    G = B = 255 exactly where R = 255 (background), 0 elsewhere."""
    red, green, blue = rgb[:, :, 0], rgb[:, :, 1], rgb[:, :, 2]
    background = red == 255
    return bool(
        (green == blue).all()
        and (green[background] == 255).all()
        and (green[~background] == 0).all()
    )


def check_boxes(boxes, image_hw: tuple[int, int], names=None) -> list[np.ndarray]:
    """``(x0, y0, x1, y1)`` boxes (one or ``(M, 4)``) checked against an ``(H, W)`` image and
    clipped to it (up to :data:`BOX_TOLERANCE_PX` of overhang is accepted); errors name the box:
    ``boxes[i] = [...]``, or ``names[i]`` where the caller names them (the app: ``box 2``)."""
    try:
        array = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise UserError(f"boxes: expected (x0, y0, x1, y1) numbers, got {boxes!r}") from err
    if array.shape == (4,):
        array = array[None]
    if array.ndim != 2 or array.shape[1] != 4:
        raise UserError(f"boxes: expected shape (M, 4) of (x0, y0, x1, y1), got {array.shape}")
    height, width = image_hw
    lo_x, lo_y = -0.5 - BOX_TOLERANCE_PX, -0.5 - BOX_TOLERANCE_PX
    hi_x, hi_y = width - 0.5 + BOX_TOLERANCE_PX, height - 0.5 + BOX_TOLERANCE_PX
    out = []
    for i, box in enumerate(array):
        name = f"boxes[{i}] = {box.tolist()}" if names is None else names[i]
        if not np.all(np.isfinite(box)):
            raise UserError(f"{name}: box contains NaN or infinite values")
        if not (box[2] > box[0] and box[3] > box[1]):
            raise UserError(f"{name}: box must have x1 > x0 and y1 > y0 (positive area)")
        if min(box[2] - box[0], box[3] - box[1]) < MIN_BOX_SIDE_PX:
            raise UserError(
                f"{name}: box is {box[2] - box[0]:g} x {box[3] - box[1]:g} pixels; each side "
                f"must be at least {MIN_BOX_SIDE_PX:g} pixel (smaller boxes hold no object)"
            )
        if box[0] < lo_x or box[1] < lo_y or box[2] > hi_x or box[3] > hi_y:
            raise UserError(
                f"{name}: box is not inside the {width}x{height} image (pixel-edge coordinates: "
                f"x in [-0.5, {width - 0.5}], y in [-0.5, {height - 0.5}])"
            )
        clipped = np.array(
            [
                max(box[0], -0.5),
                max(box[1], -0.5),
                min(box[2], width - 0.5),
                min(box[3], height - 0.5),
            ]
        )
        out.append(clipped)
    return out


# ------------------------------------------------------------------------------------------------
# COCO run-length encoding (masks in detection files), through pycocotools' mask API


def _rle_size(size, image_hw: tuple[int, int], name: str) -> tuple[int, int]:
    """An RLE's ``size`` checked (two integers) and compared with the image's ``(H, W)`` before
    anything is decoded or allocated."""
    ok = isinstance(size, list | tuple) and len(size) == 2
    if not (ok and all(isinstance(v, int) and not isinstance(v, bool) for v in size)):
        raise UserError(f"{name}: 'size' must be [H, W], two integers, got {size!r}")
    height, width = int(size[0]), int(size[1])
    if (height, width) != tuple(image_hw):
        raise UserError(
            f"{name}: RLE size {width}x{height} (W x H) does not match the image size "
            f"{image_hw[1]}x{image_hw[0]}"
        )
    return height, width


def rle_decode(rle, image_hw: tuple[int, int], name: str = "segmentation") -> np.ndarray:
    """COCO RLE -> ``(H, W)`` bool mask, for an image of ``image_hw = (H, W)``.

    Args:
        rle: ``{"size": [H, W], "counts": [...]}`` (uncompressed: run lengths alternating
            background / object, starting with background, over the mask in column-major order)
            or ``{"size": [H, W], "counts": "..."}`` (compressed string, as pycocotools writes).
        image_hw: the image's ``(H, W)``; ``size`` must equal it. It is checked before decoding,
            so the allocation is bounded by the image (itself at most `MAX_IMAGE_PIXELS`).
        name: how error messages call the RLE.

    Decoding is pycocotools' (``mask.decode``); every malformed RLE (wrong types, runs that do not
    cover ``H * W`` pixels exactly, characters outside the encoding) is a `UserError` naming it.
    """
    from pycocotools import mask as coco_mask

    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise UserError(f"{name}: expected a COCO RLE {{'size': [H, W], 'counts': ...}}")
    height, width = _rle_size(rle["size"], image_hw, name)
    counts = rle["counts"]
    if isinstance(counts, list):
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in counts):
            raise UserError(f"{name}: uncompressed RLE counts must be integers")
        if any(v < 0 for v in counts):
            raise UserError(f"{name}: RLE counts must be non-negative run lengths")
        if sum(counts) != height * width:
            raise UserError(
                f"{name}: RLE counts sum to {sum(counts)}, expected H*W = {height * width}"
            )
        compressed = coco_mask.frPyObjects({"size": [height, width], "counts": counts}, *image_hw)
    elif isinstance(counts, str | bytes):
        text = counts.encode("latin-1", "replace") if isinstance(counts, str) else counts
        # pycocotools reads 6-bit groups '0' + g (bit 5: more groups follow) up to the end.
        if not text or any(not 48 <= c < 112 for c in text) or (text[-1] - 48) & 0x20:
            raise UserError(
                f"{name}: invalid compressed RLE counts (expected pycocotools' string of "
                f"characters '0'..'o', got {counts[:40]!r})"
            )
        compressed = {"size": [height, width], "counts": text}
    else:
        raise UserError(
            f"{name}: RLE counts must be a list of run lengths or a compressed string, "
            f"got {type(counts).__name__}"
        )
    try:
        with warnings.catch_warnings():  # pycocotools' NumPy 2 copy-keyword notice
            warnings.simplefilter("ignore", DeprecationWarning)
            mask = coco_mask.decode(compressed)
    except ValueError as err:  # runs past H*W pixels
        raise UserError(f"{name}: invalid RLE for a {width}x{height} mask ({err})") from err
    # pycocotools leaves pixels after runs that end early undefined; its own (canonical) encoding
    # of the decoded mask equals a string exactly when the string's runs cover H*W pixels.
    if not isinstance(counts, list) and (
        coco_mask.encode(np.asfortranarray(mask))["counts"] != compressed["counts"]
    ):
        raise UserError(
            f"{name}: invalid RLE for a {width}x{height} mask (its runs do not cover H*W = "
            f"{height * width} pixels, or it is not pycocotools' encoding)"
        )
    return mask.astype(bool)


def rle_encode(mask: np.ndarray, compressed: bool = True) -> dict:
    """``(H, W)`` mask -> COCO RLE: pycocotools' compressed string (JSON-ready ``str``), or the
    uncompressed list of run lengths (column-major, starting with background)."""
    from pycocotools import mask as coco_mask

    mask = np.asarray(mask).astype(bool)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected (H, W), got {mask.shape}")
    size = [int(mask.shape[0]), int(mask.shape[1])]
    if compressed:
        counts = coco_mask.encode(np.asfortranarray(mask, dtype=np.uint8))["counts"]
        return {"size": size, "counts": counts.decode("ascii")}
    flat = mask.T.reshape(-1)  # column-major
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], changes, [flat.size]])).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs  # runs start with background
    return {"size": size, "counts": [int(r) for r in runs]}


# ------------------------------------------------------------------------------------------------
# detection files


@dataclasses.dataclass
class Detection:
    """One object of a detection file: a box (pixel-edge xyxy), an optional mask and labels."""

    box: np.ndarray
    mask: np.ndarray | None = None
    category_id: int | None = None
    category: str | None = None
    score: float | None = None


def read_detections(path: str | Path, image_hw: tuple[int, int]) -> list[Detection]:
    """Read a COCO-style detection file (``docs/inference.md``).

    The file is a JSON list (or ``{"detections": [...]}``) of objects
    ``{"bbox": [x, y, w, h], "category_id": int, "segmentation": RLE | "mask.png", "score": float,
    "category": str}``, every key but one of ``bbox`` / ``segmentation`` optional. ``bbox`` follows
    COCO (corner ``(x, y)`` with the image spanning ``[0, W] x [0, H]``), converted here to the
    library's pixel-edge box ``(x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5)``. ``segmentation`` is
    a COCO RLE (compressed or not) or a mask image path relative to the file (nonzero = object);
    when present its bounding box is used (polygons are not supported).

    Args:
        path: the JSON file.
        image_hw: ``(H, W)`` of the image the detections belong to (masks must match).
    """
    import json

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise UserError(f"{path}: detection file not found") from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not a readable JSON detection file ({err})") from err
    if isinstance(data, dict) and isinstance(data.get("detections"), list):
        data = data["detections"]
    if not isinstance(data, list):
        raise UserError(f"{path}: expected a JSON list of detections")
    height, width = image_hw
    detections = []
    for i, entry in enumerate(data):
        name = f"{path}: detection {i}"
        if not isinstance(entry, dict):
            raise UserError(f"{name}: expected an object with 'bbox' and/or 'segmentation'")
        mask = None
        segmentation = entry.get("segmentation")
        if isinstance(segmentation, dict):
            mask = rle_decode(segmentation, image_hw, f"{name} segmentation")
        elif isinstance(segmentation, str):
            mask_path = Path(segmentation)
            mask = (
                read_mask_file(mask_path if mask_path.is_absolute() else path.parent / mask_path)
                != 0
            )
        elif segmentation is not None:
            raise UserError(
                f"{name}: 'segmentation' must be a COCO RLE or a mask file path (polygons are "
                f"not supported)"
            )
        if mask is not None:
            if mask.shape != (height, width):
                raise UserError(
                    f"{name}: mask size {mask.shape[1]}x{mask.shape[0]} does not match the image "
                    f"size {width}x{height}"
                )
            if not mask.any():
                raise UserError(f"{name}: mask is empty (no object pixel)")
            from glissando.geometry import mask_box

            box = mask_box(mask)
        elif "bbox" in entry:
            bbox = entry["bbox"]
            numbers = isinstance(bbox, list) and len(bbox) == 4
            if not (numbers and all(_is_number(v) for v in bbox)):
                raise UserError(f"{name}: 'bbox' must be [x, y, w, h], four numbers, got {bbox!r}")
            x, y, w, h = (float(v) for v in bbox)
            box = np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5])
            try:
                box = check_boxes(box, image_hw)[0]
            except UserError as err:
                raise UserError(f"{name} (bbox {bbox}): {err}") from err
        else:
            raise UserError(f"{name}: needs a 'bbox' or a 'segmentation'")
        category_id = entry.get("category_id")
        if category_id is not None and (
            isinstance(category_id, bool) or not isinstance(category_id, int)
        ):
            raise UserError(f"{name}: 'category_id' must be an integer, got {category_id!r}")
        category = entry.get("category")
        if category is not None and not isinstance(category, str):
            raise UserError(f"{name}: 'category' must be a name, got {category!r}")
        score = entry.get("score")
        if score is not None and not (_is_number(score) and math.isfinite(score)):
            raise UserError(f"{name}: 'score' must be a finite number, got {score!r}")
        detections.append(
            Detection(
                box=box,
                mask=mask,
                category_id=category_id,
                category=category,
                score=None if score is None else float(score),
            )
        )
    return detections


def _is_number(value) -> bool:
    """A JSON number (an int or a float, not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


#: The label value of the background in NOCS ``_mask.png`` files (instance ids are 1..254).
NOCS_MASK_BACKGROUND = 255


def mask_background_value(labels: np.ndarray, background: int | None, source: str) -> int:
    """The background label of a label image: ``background`` when given, else 0 when present,
    else 255 when present (the NOCS convention), else an error asking for it."""
    if background is not None:
        if not labels.size or not (labels == background).any():
            warnings.warn(f"{source}: no pixel has the background value {background}", stacklevel=3)
        return int(background)
    if (labels == 0).any():
        return 0
    if (labels == NOCS_MASK_BACKGROUND).any():
        return NOCS_MASK_BACKGROUND
    raise UserError(
        f"{source}: the mask has neither 0 nor 255 (NOCS) pixels, so its background is unknown; "
        "give it with --mask-background VALUE (Python: background=VALUE)"
    )


def masks_from_label_image(
    path: str | Path, image_hw: tuple[int, int], background: int | None = None
) -> list[np.ndarray]:
    """Masks of a label image: every value other than the background one object, ordered by value.

    The background is ``background`` when given; otherwise 0 where the image has 0-valued pixels
    (a 0/255 or 0/1 mask is one object), else 255, the NOCS ``_mask.png`` convention (ids 1..254,
    background 255; NOCS CAMERA's RGBA masks hold the ids in R). A colour mask that is neither
    grey nor NOCS is one object (any non-black pixel).
    """
    path = Path(path)
    labels = read_mask_file(path)
    if labels.shape != tuple(image_hw):
        raise UserError(
            f"{path}: mask size {labels.shape[1]}x{labels.shape[0]} does not match the image "
            f"size {image_hw[1]}x{image_hw[0]}"
        )
    background = mask_background_value(labels, background, str(path))
    values = [v for v in np.unique(labels) if v != background]
    if not values:
        raise UserError(f"{path}: mask is empty (no pixel other than the background {background})")
    return [labels == v for v in values]


# ------------------------------------------------------------------------------------------------
# PLY


def write_ply(
    path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, binary: bool = False
) -> Path:
    """Write a point cloud as PLY (``x y z`` float32, optional ``red green blue`` uint8).

    Args:
        path: output file.
        points: (N, 3) coordinates.
        colors: optional (N, 3) uint8 colours.
        binary: ``binary_little_endian`` instead of ASCII.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {points.shape}")
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
        if colors.shape != points.shape:
            raise ValueError(f"colors: expected {points.shape}, got {colors.shape}")
    properties = ["property float x", "property float y", "property float z"]
    if colors is not None:
        properties += ["property uchar red", "property uchar green", "property uchar blue"]
    header = "\n".join(
        [
            "ply",
            f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
            "comment written by glissando",
            f"element vertex {len(points)}",
            *properties,
            "end_header",
        ]
    )
    path = Path(path)
    with path.open("wb") as handle:
        handle.write((header + "\n").encode("ascii"))
        if binary:
            fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
            if colors is not None:
                fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
            records = np.empty(len(points), dtype=fields)
            records["x"], records["y"], records["z"] = points.T
            if colors is not None:
                records["red"], records["green"], records["blue"] = colors.T
            handle.write(records.tobytes())
        else:
            # repr-exact float32 text (9 significant digits round-trip float32).
            for i in range(len(points)):
                line = " ".join(f"{v:.9g}" for v in points[i])
                if colors is not None:
                    line += " " + " ".join(str(int(c)) for c in colors[i])
                handle.write((line + "\n").encode("ascii"))
    return path
