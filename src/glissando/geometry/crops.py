"""Boxes, crops and their intrinsics: mask boxes, square crop boxes, ``K_crop`` and the bilinear
crop-and-resize (numpy and torch) that projections with ``K_crop`` land on (conventions:
:mod:`glissando.geometry`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from glissando.geometry.arrays import as_float_array, check_last_dims, is_torch

# --------------------------------------------------------------------------------------------------
# boxes, crops and intrinsics


def mask_box(mask) -> np.ndarray:
    """Tight box ``(x0, y0, x1, y1)`` of the nonzero pixels of a 2-D mask, in pixel-edge
    coordinates (a single pixel at (u, v) gives ``(u - 0.5, v - 0.5, u + 0.5, v + 0.5)``).

    Raises ``ValueError`` for an empty mask.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError("mask is empty: no box")
    return np.array(
        [cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5], dtype=np.float64
    )


def square_box(box_xyxy, margin: float = 0.0, min_size: float = 1.0):
    """Square box centred on ``box_xyxy`` with side ``max(w, h) * (1 + margin)`` (at least
    ``min_size`` pixels).

    Args:
        box_xyxy: ``(..., 4)`` ``(x0, y0, x1, y1)`` pixel-edge coordinates, numpy/sequence or torch.
        margin: relative margin (0.2 = side 20% larger than the longer box side), ``>= 0``... or
            any value ``> -1``.
        min_size: smallest allowed side in pixels (``> 0``).
    Returns:
        ``(..., 4)`` float boxes (numpy float64, or torch in the input's dtype). The box may extend
        beyond the image; :func:`crop_and_resize` pads with zeros there.
    """
    if margin <= -1:
        raise ValueError(f"margin must be > -1, got {margin}")
    if not min_size > 0:
        raise ValueError(f"min_size must be > 0, got {min_size}")
    if is_torch(box_xyxy):
        import torch

        box = box_xyxy if box_xyxy.is_floating_point() else box_xyxy.double()
        maximum, stack = torch.maximum, torch.stack
    else:
        box = np.asarray(box_xyxy, dtype=np.float64)
        maximum, stack = np.maximum, np.stack
    check_last_dims(box, (4,), "box_xyxy")
    w = box[..., 2] - box[..., 0]
    h = box[..., 3] - box[..., 1]
    if (w < 0).any() or (h < 0).any():
        raise ValueError(f"box_xyxy must have x1 >= x0 and y1 >= y0, got {box_xyxy}")
    side = maximum(w, h) * (1.0 + margin)
    side = maximum(side, side * 0 + min_size)
    cx = (box[..., 0] + box[..., 2]) / 2
    cy = (box[..., 1] + box[..., 3]) / 2
    half = side / 2
    return stack([cx - half, cy - half, cx + half, cy + half], -1)


def _crop_scale(box, out_size):
    out_w, out_h = _check_out_size(out_size)
    bw = box[..., 2] - box[..., 0]
    bh = box[..., 3] - box[..., 1]
    if (bw <= 0).any() or (bh <= 0).any():
        raise ValueError(f"box must have positive width and height, got {box}")
    return out_w / bw, out_h / bh


def _check_out_size(out_size) -> tuple[int, int]:
    if len(out_size) != 2 or any(int(v) != v or v <= 0 for v in out_size):
        raise ValueError(f"out_size must be (W, H) positive integers, got {out_size}")
    return int(out_size[0]), int(out_size[1])


def crop_intrinsics(K, box, out_size: Sequence[int]):
    """Intrinsics of a crop of ``box`` resized to ``out_size = (W, H)``.

    ``K_crop = A @ K`` with ``A = [[sx, 0, -x0 sx - 0.5], [0, sy, -y0 sy - 0.5], [0, 0, 1]]``,
    ``sx = W / (x1 - x0)``, ``sy = H / (y1 - y0)`` (pixel map ``u' = (u - x0) sx - 0.5``): for zero
    skew ``fx' = fx sx``, ``cx' = (cx - x0) sx - 0.5`` (likewise y); the full-image box
    ``(-0.5, -0.5, W - 0.5, H - 0.5)`` at size ``(W, H)`` gives ``K_crop = K``. Projecting with
    ``K_crop`` lands where :func:`crop_and_resize` puts the pixel.

    Args:
        K: ``(..., 3, 3)``; box: ``(..., 4)`` pixel-edge ``(x0, y0, x1, y1)``. Numpy or torch.
    Returns:
        ``(..., 3, 3)`` in K's dtype (numpy: float64 for integer input).
    """
    if is_torch(K):
        import torch

        box = torch.as_tensor(box, dtype=K.dtype, device=K.device)
    else:
        K = as_float_array(K, "K")
        box = np.asarray(box, dtype=K.dtype)
    check_last_dims(K, (3, 3), "K")
    check_last_dims(box, (4,), "box")
    sx, sy = _crop_scale(box, out_size)
    x0, y0 = box[..., 0], box[..., 1]
    # Built row by row from the affine pixel map (works identically for numpy and torch).
    k0 = K[..., 0, :] * sx[..., None] + K[..., 2, :] * (-x0 * sx - 0.5)[..., None]
    k1 = K[..., 1, :] * sy[..., None] + K[..., 2, :] * (-y0 * sy - 0.5)[..., None]
    k2 = K[..., 2, :] + 0 * k0
    if is_torch(K):
        import torch

        return torch.stack([k0, k1, k2], -2)
    return np.stack([k0, k1, k2], -2)


def _source_coords(box, out_size):
    """Source pixel coordinates (u, v) of the output pixel centres: ``(H,)`` rows, ``(W,)`` cols."""
    out_w, out_h = _check_out_size(out_size)
    x0, y0, x1, y1 = (float(b) for b in box)
    sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
    u = (np.arange(out_w) + 0.5) / sx + x0
    v = (np.arange(out_h) + 0.5) / sy + y0
    return u, v, sx, sy


def crop_and_resize(
    image,
    box,
    out_size: Sequence[int],
    order: int = 1,
    fill: float = 0.0,
    antialias: bool = False,
) -> np.ndarray:
    """Crop ``box`` from an image and resize it to ``out_size = (W, H)``.

    Output pixel ``(u', v')`` samples the input at ``u = (u' + 0.5) / sx + x0`` (the inverse
    of the mapping in :func:`crop_intrinsics`), so a point projected with ``K_crop`` lands on the
    same content as with ``K`` on the full image.

    Args:
        image: ``(H, W)`` or ``(H, W, C)`` numpy, uint8/integer or float.
        box: ``(x0, y0, x1, y1)`` pixel-edge coordinates; may extend past the image.
        order: 1 = bilinear on the image padded with ``fill`` (between the centre of an edge
            pixel and one pixel beyond it the value blends linearly into ``fill``, as
            ``torch.grid_sample`` with ``padding_mode="zeros"``); 0 = nearest (for masks and
            instance ids; ``floor(u + 0.5)``), ``fill`` outside.
        fill: value outside the image.
        antialias: when downscaling (scale < 1), blur with a Gaussian of
            ``sigma = (1 / scale - 1) / 2`` input pixels first (symmetric, so it moves no
            centroid). Off by default to match :func:`crop_and_resize_torch`.
    Returns:
        ``(out_h, out_w)`` or ``(out_h, out_w, C)``, same dtype as ``image`` (integers are rounded
        and clipped to the dtype's range after bilinear interpolation).
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {img.shape}")
    if order not in (0, 1):
        raise ValueError(f"order must be 0 (nearest) or 1 (bilinear), got {order}")
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise ValueError(f"box must be 4 finite numbers (x0, y0, x1, y1), got {box}")
    if box[2] <= box[0] or box[3] <= box[1]:
        raise ValueError(f"box must have x1 > x0 and y1 > y0, got {box.tolist()}")
    u, v, sx, sy = _source_coords(box, out_size)
    height, width = img.shape[:2]
    work_dtype = img.dtype if np.issubdtype(img.dtype, np.floating) else np.float64
    # Nearest sampling copies input values: it needs no float copy of the whole image (for a
    # mask or a NOCS map that copy costs more than the sampling).
    nearest_only = order == 0 and not antialias
    src = img if nearest_only else img.astype(work_dtype, copy=False)

    if antialias and order == 1 and (sx < 1 or sy < 1):
        from scipy.ndimage import gaussian_filter

        sig_y = max(0.0, (1.0 / sy - 1.0) / 2.0)
        sig_x = max(0.0, (1.0 / sx - 1.0) / 2.0)
        # Blur a padded window around the sampled area only (cheap for small boxes in big images),
        # with the fill value outside the image, exactly as the sampler sees it.
        pad_x, pad_y = int(math.ceil(4 * sig_x)) + 2, int(math.ceil(4 * sig_y)) + 2
        c0, c1 = int(math.floor(u.min())) - pad_x, int(math.ceil(u.max())) + pad_x + 1
        r0, r1 = int(math.floor(v.min())) - pad_y, int(math.ceil(v.max())) + pad_y + 1
        window = np.full((r1 - r0, c1 - c0) + img.shape[2:], fill, dtype=work_dtype)
        ir0, ir1, ic0, ic1 = max(r0, 0), min(r1, height), max(c0, 0), min(c1, width)
        if ir1 > ir0 and ic1 > ic0:
            window[ir0 - r0 : ir1 - r0, ic0 - c0 : ic1 - c0] = src[ir0:ir1, ic0:ic1]
        sigma = (sig_y, sig_x) + (0.0,) * (img.ndim - 2)
        window = gaussian_filter(window, sigma=sigma, mode="constant", cval=fill, truncate=4.0)
        out = _sample(window, u - c0, v - r0, order, fill, inside=None)
    else:
        out = _sample(src, u, v, order, fill, inside=None)

    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
    return out.astype(img.dtype, copy=False)


def _sample(src: np.ndarray, u: np.ndarray, v: np.ndarray, order: int, fill: float, inside=None):
    """Sample ``src (H, W[, C])`` on the grid ``v (h,) x u (w,)``; ``fill`` outside."""
    height, width = src.shape[:2]
    if order == 0:
        cols = np.floor(u + 0.5).astype(np.int64)
        rows = np.floor(v + 0.5).astype(np.int64)
        ok_c = (cols >= 0) & (cols < width)
        ok_r = (rows >= 0) & (rows < height)
        out = src[np.clip(rows, 0, height - 1)][:, np.clip(cols, 0, width - 1)]
        ok = ok_r[:, None] & ok_c[None, :]
        return np.where(ok.reshape(ok.shape + (1,) * (src.ndim - 2)), out, fill)
    # Bilinear on a zero-(fill-)padded image: the padded image has one ring of fill pixels, and
    # coordinates are clamped into that ring (beyond it every neighbour is fill anyway).
    padded = np.full((height + 2, width + 2) + src.shape[2:], fill, dtype=src.dtype)
    padded[1:-1, 1:-1] = src
    uc = np.clip(u, -1.0, width) + 1.0
    vc = np.clip(v, -1.0, height) + 1.0
    c0 = np.minimum(np.floor(uc).astype(np.int64), width)
    r0 = np.minimum(np.floor(vc).astype(np.int64), height)
    wu = (uc - c0).astype(src.dtype)
    wv = (vc - r0).astype(src.dtype)
    top = padded[r0]
    bottom = padded[r0 + 1]
    shape_u = (1, -1) + (1,) * (src.ndim - 2)
    shape_v = (-1, 1) + (1,) * (src.ndim - 2)
    wu_b, wv_b = wu.reshape(shape_u), wv.reshape(shape_v)
    row_top = top[:, c0] * (1 - wu_b) + top[:, c0 + 1] * wu_b
    row_bot = bottom[:, c0] * (1 - wu_b) + bottom[:, c0 + 1] * wu_b
    return row_top * (1 - wv_b) + row_bot * wv_b


def crop_and_resize_torch(images, boxes, out_size: Sequence[int], mode: str = "bilinear"):
    """Batched torch twin of :func:`crop_and_resize` (bilinear, zeros outside, no antialiasing;
    ``"nearest"`` may round exact half-pixel ties differently from the numpy version).

    Args:
        images: ``(B, C, H, W)`` float tensor.
        boxes: ``(B, 4)`` pixel-edge ``(x0, y0, x1, y1)`` per image.
        out_size: ``(W, H)`` of the output.
        mode: ``"bilinear"`` or ``"nearest"`` (``torch.nn.functional.grid_sample`` modes).
    Returns:
        ``(B, C, out_h, out_w)``; differentiable with respect to ``images`` (and ``boxes``).
    """
    import torch
    import torch.nn.functional as F

    if images.ndim != 4 or not images.is_floating_point():
        raise ValueError(f"images must be a float (B, C, H, W) tensor, got {tuple(images.shape)}")
    boxes = torch.as_tensor(boxes, dtype=images.dtype, device=images.device)
    if boxes.shape != (images.shape[0], 4):
        raise ValueError(f"boxes must be (B, 4) = ({images.shape[0]}, 4), got {tuple(boxes.shape)}")
    out_w, out_h = _check_out_size(out_size)
    height, width = images.shape[-2:]
    sx = out_w / (boxes[:, 2] - boxes[:, 0])
    sy = out_h / (boxes[:, 3] - boxes[:, 1])
    if not (torch.all(sx > 0) and torch.all(sy > 0)):
        raise ValueError("boxes must have x1 > x0 and y1 > y0")
    ar_u = torch.arange(out_w, dtype=images.dtype, device=images.device)
    ar_v = torch.arange(out_h, dtype=images.dtype, device=images.device)
    u = (ar_u[None] + 0.5) / sx[:, None] + boxes[:, :1]  # (B, out_w) source columns
    v = (ar_v[None] + 0.5) / sy[:, None] + boxes[:, 1:2]  # (B, out_h) source rows
    # grid_sample with align_corners=False: pixel u sits at normalised (2u + 1) / W - 1.
    gx = (2 * u + 1) / width - 1
    gy = (2 * v + 1) / height - 1
    grid = torch.stack(
        [gx[:, None, :].expand(-1, out_h, -1), gy[:, :, None].expand(-1, -1, out_w)], -1
    )
    return F.grid_sample(images, grid, mode=mode, padding_mode="zeros", align_corners=False)
