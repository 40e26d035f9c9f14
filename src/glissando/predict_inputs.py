"""The Predictor's inputs: images, intrinsics and masks checked and converted, and object crops.

Images come as paths, PIL images or arrays and become ``(H, W, 3)`` float32 RGB in [0, 1]
(:func:`load_image`); intrinsics are checked for a usable pinhole camera
(:func:`check_intrinsics`); masks become ``(H, W)`` bool (:func:`collect_masks`); an object's crop
box and crop are made as in training (:func:`model_crop_box`, :func:`crop_object`). Conventions as
in :mod:`glissando.predict`. Bad input raises ``UserError`` naming the argument.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from glissando.errors import UserError
from glissando.predict_io import check_image_size, open_image_file, read_mask_file


def _convert_pil(image, name: str) -> np.ndarray:
    """PIL image -> (H, W, 3) float32 in [0, 1], warning when colour information is converted."""
    from PIL import Image

    mode = image.mode
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in image.info):
        warnings.warn(f"{name}: {mode} image: alpha channel dropped", stacklevel=3)
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        warnings.warn(f"{name}: greyscale ({mode}) image converted to RGB", stacklevel=3)
        array = np.asarray(image, dtype=np.float32)
        scale = 65535.0 if mode.startswith("I;16") or array.max(initial=0) > 255 else 255.0
        array = np.clip(array / scale, 0.0, 1.0)
        return np.repeat(array[:, :, None], 3, axis=2)
    if mode == "F":
        warnings.warn(f"{name}: greyscale (F) image converted to RGB", stacklevel=3)
        return _convert_array(np.asarray(image, dtype=np.float32)[:, :, None], name, warn=False)
    if mode in ("L", "1", "LA"):
        if mode != "LA":
            warnings.warn(f"{name}: greyscale ({mode}) image converted to RGB", stacklevel=3)
        else:
            warnings.warn(f"{name}: greyscale image converted to RGB", stacklevel=3)
        image = image.convert("L").convert("RGB")
    elif mode != "RGB":
        image = image.convert("RGBA" if "A" in mode or mode == "P" else "RGB").convert("RGB")
    assert isinstance(image, Image.Image)
    return np.asarray(image, dtype=np.float32) * np.float32(1.0 / 255.0)


def _convert_array(array: np.ndarray, name: str, warn: bool = True) -> np.ndarray:
    """Numpy (H, W), (H, W, 1|3|4) -> (H, W, 3) float32 in [0, 1]."""
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise UserError(
            f"{name}: expected an RGB image (H, W, 3) (or (H, W), (H, W, 4)), got {array.shape}"
        )
    check_image_size((array.shape[1], array.shape[0]), name)
    if array.shape[2] == 4:
        if warn:
            warnings.warn(f"{name}: RGBA image: alpha channel dropped", stacklevel=3)
        array = array[:, :, :3]
    elif array.shape[2] == 1:
        if warn:
            warnings.warn(f"{name}: greyscale image converted to RGB", stacklevel=3)
        array = np.repeat(array, 3, axis=2)
    if array.dtype == np.uint8:
        out = array.astype(np.float32) * np.float32(1.0 / 255.0)
    elif array.dtype == np.uint16:
        out = array.astype(np.float32) * np.float32(1.0 / 65535.0)
    elif np.issubdtype(array.dtype, np.floating):
        out = array.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise UserError(f"{name}: image contains NaN or infinite values")
        lo, hi = float(out.min(initial=0.0)), float(out.max(initial=0.0))
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            raise UserError(
                f"{name}: float images must be RGB in [0, 1], got values in [{lo:.3g}, {hi:.3g}] "
                f"(pass uint8 for 0..255 images)"
            )
        out = np.clip(out, 0.0, 1.0)
    else:
        raise UserError(f"{name}: unsupported image dtype {array.dtype} (use uint8 or float)")
    if out.shape[0] < 2 or out.shape[1] < 2:
        raise UserError(f"{name}: image is too small ({out.shape[1]}x{out.shape[0]} pixels)")
    return np.ascontiguousarray(out)


#: EXIF Orientation values (tag 0x0112) -> how viewers show the stored pixels (1: as stored).
EXIF_ORIENTATIONS = {
    2: "mirrored",
    3: "rotated 180 deg",
    4: "flipped upside down",
    5: "mirrored and rotated",
    6: "rotated 90 deg clockwise",
    7: "mirrored and rotated",
    8: "rotated 90 deg counter-clockwise",
}


def _warn_exif_orientation(pil, name: str) -> None:
    """Warn when viewers show the photo turned: boxes drawn on the turned view would be wrong."""
    orientation = pil.getexif().get(0x0112)
    if orientation in EXIF_ORIENTATIONS:
        warnings.warn(
            f"{name}: EXIF orientation {orientation} (viewers show it "
            f"{EXIF_ORIENTATIONS[orientation]}) is not applied: boxes, masks and intrinsics refer "
            f"to the stored {pil.width}x{pil.height} pixels",
            stacklevel=4,
        )


def load_image(image, name: str = "image") -> np.ndarray:
    """Any supported image -> ``(H, W, 3)`` float32 RGB in [0, 1].

    Args:
        image: a file path (any format Pillow reads), a ``PIL.Image``, a numpy array ``(H, W, 3)``
            (also ``(H, W)`` greyscale and ``(H, W, 4)`` RGBA, converted with a warning) of dtype
            uint8 (0..255), uint16 (0..65535) or float (0..1), or a torch tensor ``(3, H, W)``
            float in [0, 1] (the library's in-memory layout).
        name: how error messages and warnings call the image.

    A file's EXIF orientation is not applied (the pixels are used as stored), with a warning
    where it turns the photo in viewers.

    Raises:
        UserError: the file is missing or cannot be decoded (for example a truncated PNG), or the
            array has an unsupported shape, dtype or range. The message names the file.
    """
    from PIL import Image

    if isinstance(image, str | Path):
        path = Path(image)
        with open_image_file(path, "image") as pil:
            _warn_exif_orientation(pil, str(path))
            return _convert_pil(pil, str(path))
    if isinstance(image, Image.Image):
        return _convert_pil(image, name)
    if type(image).__module__.startswith("torch"):
        tensor = image.detach().cpu()
        if tensor.dim() != 3 or tensor.shape[0] not in (1, 3, 4):
            raise UserError(f"{name}: expected a (3, H, W) tensor, got {tuple(tensor.shape)}")
        return _convert_array(tensor.permute(1, 2, 0).numpy(), name)
    if isinstance(image, np.ndarray):
        return _convert_array(image, name)
    raise UserError(
        f"{name}: expected a file path, PIL image, numpy array or torch tensor, "
        f"got {type(image).__name__}"
    )


#: Plausible focal lengths (pixels): below 1 or above 1e6 a pose decoded with them is meaningless
#: (fx = 1e-30 put every object at depth 0).
FOCAL_RANGE_PX = (1.0, 1e6)
#: Largest fy / fx (or fx / fy) accepted: real sensors are within a few per cent of 1.
MAX_PIXEL_ASPECT = 4.0


def check_intrinsics(K, name: str = "K") -> np.ndarray:
    """Validate camera intrinsics: ``(3, 3)`` or ``(fx, fy, cx, cy)`` -> ``(3, 3)`` float64.

    Requires finite values, focal lengths in `FOCAL_RANGE_PX`, a pixel aspect ``fy / fx`` within
    `MAX_PIXEL_ASPECT` of 1, a principal point within 1e6 pixels and a last row ``(0, 0, 1)``
    (skew allowed).
    """
    try:
        array = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise UserError(f"{name}: intrinsics must be numbers, got {K!r}") from err
    if array.shape == (4,):
        fx, fy, cx, cy = array
        array = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif array.shape != (3, 3):
        raise UserError(
            f"{name}: intrinsics must be a 3x3 matrix or (fx, fy, cx, cy), got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise UserError(f"{name}: intrinsics contain NaN or infinite values: {array.tolist()}")
    if not (array[0, 0] > 0 and array[1, 1] > 0):
        raise UserError(
            f"{name}: focal lengths must be positive pixels, got fx={array[0, 0]}, fy={array[1, 1]}"
        )
    fx, fy = float(array[0, 0]), float(array[1, 1])
    if not (FOCAL_RANGE_PX[0] <= min(fx, fy) and max(fx, fy) <= FOCAL_RANGE_PX[1]):
        raise UserError(
            f"{name}: focal lengths fx={fx:g}, fy={fy:g} are outside {FOCAL_RANGE_PX[0]:g}.."
            f"{FOCAL_RANGE_PX[1]:g} pixels (a camera's focal length is its image width in pixels "
            "divided by 2 tan(horizontal field of view / 2): about 500-600 for a 640x480 camera)"
        )
    if not (1 / MAX_PIXEL_ASPECT <= fy / fx <= MAX_PIXEL_ASPECT):
        raise UserError(
            f"{name}: fy / fx = {fy / fx:g} is not a camera's pixel aspect ratio (expected "
            f"{1 / MAX_PIXEL_ASPECT:g}..{MAX_PIXEL_ASPECT:g}, 1 for square pixels)"
        )
    if max(abs(array[0, 2]), abs(array[1, 2])) > FOCAL_RANGE_PX[1]:
        raise UserError(
            f"{name}: principal point ({array[0, 2]:g}, {array[1, 2]:g}) is implausibly far "
            "from the image (pixels; usually near the image centre)"
        )
    if not np.allclose(array[1, 0], 0) or not np.allclose(array[2], [0.0, 0.0, 1.0]):
        raise UserError(
            f"{name}: not a pinhole intrinsics matrix (expected [[fx, s, cx], [0, fy, cy], "
            f"[0, 0, 1]]), got {array.tolist()}"
        )
    return array


def _load_mask(mask, name: str) -> np.ndarray:
    from PIL import Image

    if isinstance(mask, str | Path):
        return read_mask_file(mask) != 0
    if isinstance(mask, Image.Image):
        mask = np.asarray(mask)
    array = np.asarray(mask.detach().cpu() if hasattr(mask, "detach") else mask)
    if array.ndim != 2:
        raise UserError(f"{name}: a mask must be a 2-D (H, W) array, got shape {array.shape}")
    return array != 0


def collect_masks(masks, image_hw: tuple[int, int]) -> list[np.ndarray]:
    """The object masks of one image as ``(H, W)`` bool arrays: one mask (a path, an ``(H, W)``
    array) or several (a list, an ``(N, H, W)`` array); ``UserError`` naming the mask when its
    size differs from ``image_hw`` or it is empty."""
    if isinstance(masks, str | Path) or (hasattr(masks, "ndim") and masks.ndim == 2):
        masks = [masks]
    elif hasattr(masks, "ndim") and masks.ndim == 3:
        masks = list(masks)
    out = []
    for i, mask in enumerate(masks):
        name = f"masks[{i}]" if not isinstance(mask, str | Path) else str(mask)
        array = _load_mask(mask, name)
        if array.shape != image_hw:
            raise UserError(
                f"{name}: mask size {array.shape[1]}x{array.shape[0]} does not match the image "
                f"size {image_hw[1]}x{image_hw[0]} (W x H)"
            )
        if not array.any():
            raise UserError(f"{name}: mask is empty (no object pixel)")
        out.append(array)
    return out


def model_crop_box(
    object_box: np.ndarray, margin: float, image_size: tuple[int, int]
) -> np.ndarray:
    """The crop box for an object box: square with ``margin`` (as the NOCS loader), or, for a
    non-square model input ``image_size = (H, W)``, the smallest box of aspect ``W / H``."""
    from glissando import geometry

    height, width = image_size
    if height == width:
        return np.asarray(geometry.square_box(object_box, margin), dtype=np.float64)
    from glissando.data.crops import aspect_box

    return aspect_box(object_box, margin, width / height)


def crop_object(image: np.ndarray, box: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Bilinear crop of ``box`` from ``image (H, W, 3)`` float32, zeros outside (only the window
    the sampler can touch is copied)."""
    from glissando import geometry
    from glissando.data.crops import crop_window

    window, shifted = crop_window(image, box)
    return geometry.crop_and_resize(window, shifted, size_wh)
