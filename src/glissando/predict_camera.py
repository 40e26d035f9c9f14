"""Intrinsics of a photo taken without calibration: from its EXIF tags, else a field-of-view guess.

A photo's pinhole intrinsics ``(fx, fy, cx, cy)`` in pixels (pixel centres at integers, as
everywhere in the library) follow from the focal length in pixels; EXIF gives it in one of two
ways (:func:`exif_intrinsics`):

- ``FocalLengthIn35mmFilm`` (tag 0xA405, millimetres): the focal length that gives a 36 x 24 mm
  frame the same field of view. The equivalence is by the diagonal (the frame's is 43.27 mm), so
  ``f_px = f_35 * hypot(W, H) / 43.27`` for an image of ``W x H`` pixels; this holds for any
  resizing of the photo, and for crops only when the camera computed the tag for the crop.
- ``FocalLength`` (0x920A, millimetres) with the sensor's pixel density ``FocalPlaneXResolution``
  (0xA20E) in ``FocalPlaneResolutionUnit`` (0xA210: 2 inch, the default, 3 cm, 4 mm, 5 um):
  ``f_px = FocalLength * FocalPlaneXResolution / unit_mm``, rescaled by ``W / PixelXDimension``
  (0xA002) when the photo was resized since the camera wrote the tags.

Without either, :func:`fov_intrinsics` assumes a horizontal field of view (default
:data:`DEFAULT_FOV_DEG`). EXIF has no principal point: it is the image centre
``((W - 1) / 2, (H - 1) / 2)`` in every case, and the pixels are square.

Why it matters: the network reads an object's depth from its appearance in the crop and the crop's
intrinsics, so a focal length off by a factor ``k`` puts the object at about ``k`` times its
depth (the lateral position ``x = z (u - cx) / f`` keeps its angle); docs/inference.md and the
measurement in docs/results.md.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from glissando.errors import UserError

#: Horizontal field of view assumed for a photo without usable EXIF, degrees: between NOCS
#: CAMERA's 58 and a phone's main camera (26 mm equivalent: about 67 degrees on a 4:3 photo).
DEFAULT_FOV_DEG = 60.0
#: Fields of view accepted for ``fov_deg``, degrees (a pinhole model has none of 180).
FOV_RANGE_DEG = (1.0, 170.0)
#: The 36 x 24 mm frame's diagonal, mm: the reference of ``FocalLengthIn35mmFilm``.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
#: Horizontal fields of view that EXIF focal lengths may give, degrees; outside, the tags are taken
#: to be wrong (a 35 mm equivalent of 1 mm, a resolution in the wrong unit) and ignored.
PLAUSIBLE_EXIF_FOV_DEG = (2.0, 150.0)

EXIF_IFD = 0x8769
TAG_FOCAL_LENGTH = 0x920A
TAG_FOCAL_LENGTH_35MM = 0xA405
TAG_FOCAL_PLANE_X_RESOLUTION = 0xA20E
TAG_FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
TAG_PIXEL_X_DIMENSION = 0xA002
#: FocalPlaneResolutionUnit values -> millimetres per unit (EXIF 2.3; 4 and 5 from DNG).
RESOLUTION_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics and where they came from.

    Attributes:
        K: (3, 3) float64 pinhole matrix, pixels.
        source: ``"given"``, ``"exif: <tags and values>"`` or ``"guess: <F> deg horizontal FOV"``
            (with the reason the EXIF was not used in parentheses, when there was EXIF).
    """

    K: np.ndarray
    source: str

    def describe(self) -> str:
        """``fx=... fy=... cx=... cy=... (source)``: one line for a command's output."""
        K = self.K
        return (
            f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f} ({self.source})"
        )


def check_fov_deg(fov_deg, name: str = "fov_deg") -> float:
    """``fov_deg`` as a float inside :data:`FOV_RANGE_DEG`, else a ``UserError`` naming it."""
    lo, hi = FOV_RANGE_DEG
    real = isinstance(fov_deg, int | float) and not isinstance(fov_deg, bool)
    if not (real and math.isfinite(fov_deg) and lo <= fov_deg <= hi):
        raise UserError(
            f"{name}: expected a horizontal field of view in degrees, {lo:g}..{hi:g}, got "
            f"{fov_deg!r} (phones' main cameras: about 65-70; NOCS CAMERA: 58)"
        )
    return float(fov_deg)


def _pinhole(focal_px: float, width: int, height: int) -> np.ndarray:
    """Square pixels of ``focal_px``, principal point at the image centre."""
    return np.array(
        [[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


def fov_intrinsics(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> CameraIntrinsics:
    """The guess for a ``width x height`` photo: horizontal field of view ``fov_deg``,
    ``fx = fy = (W / 2) / tan(fov / 2)``, principal point at the centre."""
    fov_deg = check_fov_deg(fov_deg)
    focal = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    source = f"guess: {fov_deg:g} deg horizontal FOV"
    return CameraIntrinsics(_pinhole(focal, width, height), source)


def _number(value) -> float | None:
    """An EXIF number (int, ``IFDRational``, a 1-tuple) as a finite positive float, else None."""
    if isinstance(value, tuple | list) and len(value) == 1:
        value = value[0]
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def _exif_tags(exif) -> dict[int, object]:
    """The tags of the main IFD and of the Exif sub-IFD (where cameras write the focal tags; a
    file may also hold them in the main IFD), the sub-IFD's winning."""
    tags = dict(exif.items()) if exif is not None else {}
    try:
        tags.update(exif.get_ifd(EXIF_IFD))
    except (AttributeError, KeyError, OSError, ValueError, TypeError):
        pass
    return tags


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def exif_intrinsics(exif, width: int, height: int) -> tuple[CameraIntrinsics | None, str]:
    """Intrinsics from a photo's EXIF (the module docstring's two ways, 35 mm equivalent first).

    Args:
        exif: a ``PIL.Image.Exif`` (``image.getexif()``) or None.
        width, height: the photo's size in pixels as stored (EXIF orientation not applied).

    Returns:
        ``(intrinsics, "")`` when the tags give a plausible focal length, else ``(None, why)``
        with why they did not (``"no EXIF focal length"``, ...), for the guess's source text.
    """
    tags = _exif_tags(exif)
    focal_35 = _number(tags.get(TAG_FOCAL_LENGTH_35MM))  # 0 means unknown: None here
    focal_mm = _number(tags.get(TAG_FOCAL_LENGTH))
    candidates = []
    if focal_35 is not None:
        focal_px = focal_35 * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM
        candidates.append((focal_px, f"exif: FocalLengthIn35mmFilm {_fmt(focal_35)} mm"))
    resolution = _number(tags.get(TAG_FOCAL_PLANE_X_RESOLUTION))
    if focal_mm is not None and resolution is not None:
        unit = tags.get(TAG_FOCAL_PLANE_RESOLUTION_UNIT, 2)
        unit_mm = RESOLUTION_UNIT_MM.get(int(unit) if _number(unit) else 2)
        if unit_mm is not None:
            focal_px = focal_mm * resolution / unit_mm
            source = f"exif: FocalLength {_fmt(focal_mm)} mm, FocalPlaneXResolution"
            recorded_width = _number(tags.get(TAG_PIXEL_X_DIMENSION))
            if recorded_width is not None and round(recorded_width) != width:
                focal_px *= width / recorded_width  # resized since the camera wrote the tags
                source += f" for {round(recorded_width)} px wide"
            candidates.append((focal_px, f"{source} ({_fmt(resolution)} per {unit_mm:g} mm)"))
    if not candidates:
        if focal_mm is not None:
            return None, f"EXIF FocalLength {_fmt(focal_mm)} mm without the sensor size"
        return None, "no EXIF focal length" if tags else "no EXIF"
    lo, hi = PLAUSIBLE_EXIF_FOV_DEG
    for focal_px, source in candidates:
        fov = math.degrees(2.0 * math.atan((width / 2.0) / focal_px))
        if lo <= fov <= hi:
            return CameraIntrinsics(_pinhole(focal_px, width, height), source), ""
    focal_px, source = candidates[0]
    fov = math.degrees(2.0 * math.atan((width / 2.0) / focal_px))
    return None, f"{source[len('exif: ') :]} gives an implausible {fov:.3g} deg horizontal FOV"


def photo_intrinsics(
    image_path: str | Path, fov_deg: float | None = None, warn: bool = True
) -> CameraIntrinsics:
    """The intrinsics of a photo file without calibration: EXIF (:func:`exif_intrinsics`), else
    the ``fov_deg`` guess (default :data:`DEFAULT_FOV_DEG`); with ``fov_deg`` given, the guess
    even when there is EXIF (the user's statement wins).

    Warns (``warn``) that a guess was used: metric depth and size are then only as good as it.
    Raises ``UserError`` naming the file when it cannot be read.
    """
    from glissando.predict_io import open_image_file

    path = Path(image_path)
    with open_image_file(path, "image") as pil:
        width, height = pil.size
        exif = pil.getexif()
    if fov_deg is not None:
        return fov_intrinsics(width, height, fov_deg)
    found, why_not = exif_intrinsics(exif, width, height)
    if found is not None:
        return found
    guess = fov_intrinsics(width, height, DEFAULT_FOV_DEG)
    guess = dataclasses.replace(guess, source=f"{guess.source} ({why_not})")
    if warn:
        warnings.warn(
            f"{path}: {why_not}; assuming a {DEFAULT_FOV_DEG:g} deg horizontal field of view "
            "(metric depth and size scale with the focal length: give --intrinsics or --fov-deg)",
            stacklevel=2,
        )
    return guess
