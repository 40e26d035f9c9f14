"""Decoding of the per-image files of the NOCS on-disk format (docs/formats.md 1.2).

Every reader takes a path and returns a numpy array; a missing or undecodable file raises
:class:`glissando.data.schema.SampleError` naming the file (loaders count and skip it, or re-raise
with ``strict=True``).

Conventions: arrays are row-major ``(H, W[, C])``; the pixel ``(u, v)`` is ``array[v, u]``;
depth is returned in metres (float32, 0 = invalid); NOCS coordinates in [0, 1] with the z flip
of the PNG encoding already undone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from glissando.data.schema import SampleError

#: Mask value of background pixels in both CAMERA and Real masks.
MASK_BACKGROUND = 255
#: CAMERA synthetic depth value meaning "no depth".
CAMERA_NO_DEPTH_MM = 32001


def open_image(path: str | Path):
    """Open and decode an image file as a loaded PIL image (SampleError naming the file)."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as image:
            image.load()
            return image
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError, SyntaxError) as err:
        raise SampleError(f"{path}: cannot decode image ({err})") from err


def read_image_array(path: str | Path) -> np.ndarray:
    """Decode an image file as a numpy array in its stored mode (palette images as RGBA), with
    ``SampleError`` naming the file when it is missing or not decodable."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode == "P":
                image = image.convert("RGBA")
            return np.asarray(image)
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError, SyntaxError) as err:
        raise SampleError(f"{path}: cannot decode image ({err})") from err


def read_color(path: str | Path) -> np.ndarray:
    """Read an 8-bit colour image as ``(H, W, 3) uint8`` RGB (alpha dropped, grey expanded)."""
    array = read_image_array(path)
    if array.dtype != np.uint8:
        raise SampleError(f"{path}: colour image has dtype {array.dtype}, expected 8-bit")
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim == 3 and array.shape[2] >= 3:
        return np.ascontiguousarray(array[:, :, :3])
    raise SampleError(f"{path}: colour image has shape {array.shape}, expected (H, W, 3)")


def read_mask(path: str | Path) -> np.ndarray:
    """Read an instance mask as ``(H, W) uint8`` ids, 255 = background.

    Real masks are 8-bit greyscale; CAMERA masks are RGBA whose first (R) channel holds the id.
    """
    array = read_image_array(path)
    if array.ndim == 3:
        array = array[:, :, 0]
    if array.ndim != 2:
        raise SampleError(f"{path}: mask has shape {array.shape}, expected (H, W) or (H, W, C)")
    if array.dtype != np.uint8:
        if array.max(initial=0) > 255:
            raise SampleError(f"{path}: mask values exceed 255 (dtype {array.dtype})")
        array = array.astype(np.uint8)
    return np.ascontiguousarray(array)


def decode_depth_mm(array: np.ndarray, path: str | Path = "<array>") -> np.ndarray:
    """Decode a depth PNG's pixels to ``(H, W) float32`` millimetres (0 = invalid).

    Accepts the 2-D uint16 form (Real, ``camera_full_depths``) and the 3/4-channel 8-bit CAMERA
    form, where ``depth_mm = G * 256 + R`` and 32001 means "no depth".
    """
    if array.ndim == 2:
        return array.astype(np.float32)
    if array.ndim == 3 and array.shape[2] >= 3 and array.dtype == np.uint8:
        depth = array[:, :, 1].astype(np.int32) * 256 + array[:, :, 0].astype(np.int32)
        depth[depth == CAMERA_NO_DEPTH_MM] = 0
        return depth.astype(np.float32)
    raise SampleError(f"{path}: depth image has shape {array.shape} dtype {array.dtype}")


def read_depth(path: str | Path) -> np.ndarray:
    """Read a NOCS depth PNG as ``(H, W) float32`` metres (0 = invalid); see `decode_depth_mm`."""
    return decode_depth_mm(read_image_array(path), path) / np.float32(1000.0)


def read_coord(path: str | Path) -> np.ndarray:
    """Read a NOCS map as ``(H, W, 3) float32`` in [0, 1], channels x, y, z.

    The PNG stores ``1 - z``: this undoes it (``c_z = 1 - png_z / 255``). The centred canonical
    point of a pixel is the returned value minus 0.5. Background pixels hold junk: apply a mask.
    """
    return decode_coord(read_image_array(path), path)


def decode_coord(array: np.ndarray, path: str | Path) -> np.ndarray:
    """A decoded NOCS-map PNG (or a window of one), ``(h, w, 3 or 4) uint8`` -> ``(h, w, 3)
    float32`` in [0, 1], channels x, y, z, with the PNG's ``1 - z`` undone (`read_coord`);
    ``path`` names the file in the error."""
    if array.ndim != 3 or array.shape[2] < 3 or array.dtype != np.uint8:
        raise SampleError(f"{path}: coord map has shape {array.shape} dtype {array.dtype}")
    coord = array[:, :, :3].astype(np.float32) / np.float32(255.0)
    coord[:, :, 2] = 1.0 - coord[:, :, 2]
    return coord


def parse_meta(path: str | Path) -> list[tuple[int, int, str]]:
    """Parse a ``_meta.txt``: one ``(inst_id, class_id, model_key)`` per line.

    ``model_key`` is ``"<synset>/<model_id>"`` for CAMERA lines (4 fields) and the model name
    (for example ``mug2_scene3_norm``) for Real lines (3 fields).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise SampleError(f"{path}: cannot read ({err})") from err
    rows = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        try:
            if len(fields) == 4:
                rows.append((int(fields[0]), int(fields[1]), f"{fields[2]}/{fields[3]}"))
            elif len(fields) == 3:
                rows.append((int(fields[0]), int(fields[1]), fields[2]))
            else:
                raise ValueError(f"{len(fields)} fields")
        except ValueError as err:
            raise SampleError(
                f"{path}:{line_number}: malformed meta line {line!r} ({err})"
            ) from err
    return rows


def read_vector_file(path: str | Path, shape: tuple[int, ...]) -> np.ndarray:
    """Read whitespace-separated floats (``bbox.txt``: (2, 3); ``_norm.txt``: (3,)) as float64."""
    path = Path(path)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError) as err:
        raise SampleError(f"{path}: cannot parse numbers ({err})") from err
    if values.size != int(np.prod(shape)) or not np.all(np.isfinite(values)):
        raise SampleError(
            f"{path}: expected {int(np.prod(shape))} finite numbers, got {values.size}"
        )
    return values.reshape(shape)
