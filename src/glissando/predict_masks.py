"""An object's mask from its box, for models trained on masked crops (``config.input_masked``).

Such a model saw every training crop with the background set to black; a box alone leaves the
background in, and the crop then is unlike any it was trained on (docs/results.md, "Masks from
boxes", measures what that costs). :func:`box_mask` segments the object inside a user's box with
OpenCV's GrabCut (Rother et al. 2004: colour Gaussian mixtures for the object and the background,
and a graph cut between them), which needs no trained weights: the pixels outside the box are the
background's samples, those inside may be either. It was chosen by that measurement over the
unmasked box crop and the ellipse inscribed in the box.

GrabCut runs on the box and a ring of background around it (:data:`GRABCUT_CONTEXT`), resampled
so that the longer side is at most :data:`GRABCUT_MAX_SIDE` pixels: its time per object (about
0.1-0.3 s on one CPU core, docs/results.md) does not grow with the photo's size, and its mask is
still finer than the crop the network sees. OpenCV's random generator is seeded first, so the
same input gives the same mask.

Boxes are ``(x0, y0, x1, y1)`` in pixel-edge coordinates (:mod:`glissando.predict`); masks are
``(H, W)`` bool arrays of the full image.
"""

from __future__ import annotations

import math

import numpy as np

from glissando.errors import UserError

#: Ways to make a mask from a box: ``"grabcut"`` (:func:`grabcut_mask`) or ``"none"`` (the crop
#: keeps the background).
BOX_MASK_METHODS = ("grabcut", "none")
DEFAULT_BOX_MASK = "grabcut"
#: GrabCut iterations (OpenCV's examples use 5; measured in docs/results.md).
GRABCUT_ITERATIONS = 5
#: Longer side, in pixels, of the region GrabCut runs on (box plus context, resampled to it).
GRABCUT_MAX_SIDE = 256
#: Background ring around the box that GrabCut samples, as a fraction of the box's longer side.
GRABCUT_CONTEXT = 0.25
#: Fixed seed of OpenCV's random generator (GrabCut's k-means initialisation).
GRABCUT_SEED = 0


def check_box_mask_method(method, name: str = "box_mask") -> str:
    """``method`` if it is one of :data:`BOX_MASK_METHODS`, else a ``UserError`` naming it."""
    if method not in BOX_MASK_METHODS:
        raise UserError(f"{name}: expected one of {', '.join(BOX_MASK_METHODS)}, got {method!r}")
    return method


def _import_cv2():
    try:
        import cv2
    except ImportError as err:  # a dependency (pyproject.toml); missing only in a broken install
        raise UserError(
            "masks from boxes need OpenCV (pip install opencv-python-headless), or pass "
            "box_mask='none' (glissando predict --box-mask none)"
        ) from err
    return cv2


def _box_pixels(box, width: int, height: int) -> tuple[int, int, int, int]:
    """Column and row ranges ``(c0, r0, c1, r1)`` (inclusive) of the pixels whose centres lie in
    the pixel-edge ``box``, clipped to the image; at least one pixel each way."""
    x0, y0, x1, y1 = (float(v) for v in box)
    c0 = min(max(math.ceil(x0), 0), width - 1)
    r0 = min(max(math.ceil(y0), 0), height - 1)
    c1 = max(min(math.floor(x1), width - 1), c0)
    r1 = max(min(math.floor(y1), height - 1), r0)
    return c0, r0, c1, r1


def grabcut_mask(
    image: np.ndarray,
    box,
    *,
    iterations: int = GRABCUT_ITERATIONS,
    max_side: int = GRABCUT_MAX_SIDE,
    context: float = GRABCUT_CONTEXT,
) -> np.ndarray:
    """GrabCut's object pixels inside ``box``.

    Args:
        image: ``(H, W, 3)`` float32 RGB in [0, 1] (:func:`glissando.predict_inputs.load_image`).
        box: ``(x0, y0, x1, y1)`` pixel-edge box of one object, inside the image.
        iterations, max_side, context: see the module constants of the same meaning.

    Returns:
        ``(H, W)`` bool mask, False outside the box; empty where GrabCut found no object.
    """
    cv2 = _import_cv2()
    height, width = image.shape[:2]
    c0, r0, c1, r1 = _box_pixels(box, width, height)
    grow = int(math.ceil(context * max(c1 - c0 + 1, r1 - r0 + 1)))
    g0, h0 = max(c0 - grow, 0), max(r0 - grow, 0)
    g1, h1 = min(c1 + grow, width - 1), min(r1 + grow, height - 1)
    region = np.round(image[h0 : h1 + 1, g0 : g1 + 1] * 255.0).astype(np.uint8)
    region_h, region_w = region.shape[:2]
    scale = min(1.0, max_side / max(region_w, region_h))
    small_w, small_h = max(1, round(region_w * scale)), max(1, round(region_h * scale))
    small = cv2.resize(region, (small_w, small_h), interpolation=cv2.INTER_AREA)
    small = np.ascontiguousarray(small)
    # The box in the resampled region: pixels [x, x + w) x [y, y + h).
    x = int(math.floor((c0 - g0) * small_w / region_w))
    y = int(math.floor((r0 - h0) * small_h / region_h))
    x_end = int(math.ceil((c1 + 1 - g0) * small_w / region_w))
    y_end = int(math.ceil((r1 + 1 - h0) * small_h / region_h))
    if x == 0 and y == 0 and x_end >= small_w and y_end >= small_h:
        # A box over the whole image leaves GrabCut no background sample: take its outer 2%.
        inset_x, inset_y = max(1, small_w // 50), max(1, small_h // 50)
        x, y, x_end, y_end = inset_x, inset_y, small_w - inset_x, small_h - inset_y
    if x_end - x < 2 or y_end - y < 2:
        return filled_box_mask(box, width, height)  # too small to segment: the box is the mask
    labels = np.zeros((small_h, small_w), np.uint8)
    background_model = np.zeros((1, 65), np.float64)
    foreground_model = np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(GRABCUT_SEED)
    cv2.grabCut(
        small,
        labels,
        (x, y, x_end - x, y_end - y),
        background_model,
        foreground_model,
        int(iterations),
        cv2.GC_INIT_WITH_RECT,
    )
    foreground = ((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)).astype(np.float32)
    if scale < 1.0:
        foreground = cv2.resize(foreground, (region_w, region_h), interpolation=cv2.INTER_LINEAR)
    mask = np.zeros((height, width), bool)
    mask[h0 : h1 + 1, g0 : g1 + 1] = foreground > 0.5
    inside = np.zeros_like(mask)
    inside[r0 : r1 + 1, c0 : c1 + 1] = True
    return mask & inside


def filled_box_mask(box, width: int, height: int) -> np.ndarray:
    """The ``(H, W)`` bool mask of the pixels whose centres lie in the pixel-edge ``box`` (clipped
    to the image, at least one pixel): what a box without a mask crops."""
    c0, r0, c1, r1 = _box_pixels(box, width, height)
    mask = np.zeros((height, width), bool)
    mask[r0 : r1 + 1, c0 : c1 + 1] = True
    return mask


def box_mask(image: np.ndarray, box, method: str = DEFAULT_BOX_MASK) -> np.ndarray | None:
    """The mask of the object in ``box`` by ``method`` (:data:`BOX_MASK_METHODS`): an ``(H, W)``
    bool array, or None for ``"none"`` and where GrabCut found no object pixel."""
    method = check_box_mask_method(method)
    if method == "none":
        return None
    mask = grabcut_mask(image, box)
    return mask if mask.any() else None
