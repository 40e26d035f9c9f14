"""NOCS (CAMERA synthetic, REAL275) loader: index building, ground truth, object crops.

Layout and encodings: docs/formats.md 1. Splits and their folders under the dataset ``root``
(images; models; pose source; intrinsics):

- ``camera_train``: ``CAMERA/train``; ``obj_models/train``; Umeyama (exact); CAMERA K
- ``camera_val``: ``CAMERA/val``; ``obj_models/val``; Umeyama (exact); CAMERA K
- ``camera_test``: ``CAMERA/test``; ``obj_models/test``; Umeyama (exact); CAMERA K
- ``real_train``: ``Real/train``; ``obj_models/real_train``; PnP with s from ``_norm.txt``; Real K
- ``real_test``: ``Real/test``; ``obj_models/real_test``; ``gts/real_test`` pickles; Real K

(``camera_test`` is the synthetic generator's held-out split.) SPD ``<image>_label.pkl`` files,
when present beside an image, are used for its poses instead (``use_spd_labels=True``).

Ground truth, in the project's convention ``x_cam = s R x_nocs + t`` (OpenCV frame, metres,
``x_nocs = coord - 0.5``, s = metric bbox diagonal):

- CAMERA: back-project the instance's valid depth pixels with K and align ``coord - 0.5`` to them
  with Umeyama (reproduces the official ground truth exactly on CAMERA);
- Real train: PnP (:mod:`glissando.data.pnp`) of ``s (coord - 0.5)`` against the pixel positions
  with ``s = ||extents of <model>_norm.txt||``, started from the DLT and from a rigid RANSAC
  Umeyama on depth; the median reprojection error must stay under ``max_reprojection_px``;
- Real test: ``gts/real_test/results_real_test_<scene>_<image>.pkl``: ``gt_RTs`` in ascending
  mask instance id after dropping class-0 instances; ``s = cbrt(det(sR))``.

Distractors (class 0) and instances absent from the mask are never targets (as in the official
NOCS code; both are counted). Filtering (``spd_filter=True``, the default, follows
Object-DeformNet's training data): drop instances with fewer than 64 valid-depth pixels, and drop
an image any of whose instance boxes is wider than 600 or taller than 440 px. These shape
training data only: evaluation builds its splits with ``spd_filter=False``
(``DatasetOptions.training_filters``), as the official evaluation scores every visible object.
The broken CAMERA val bottle mesh is always skipped. Every skipped instance or image whose files
are bad (missing, unreadable, empty mask, degenerate alignment, missing mesh
when points are needed) is counted with its reason in ``dataset.summary()``; ``strict=True``
raises :class:`SampleError` naming the file instead.

The index (one record per usable instance, with its pose) is built once, in parallel, and cached
as JSON in ``<cache_dir>/index/`` keyed by the split, the options and the names, sizes and
modification times of the split's files (see :func:`build_index`).
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from glissando import geometry
from glissando.categories import NOCS_CATEGORIES
from glissando.data.augment import (
    check_occlusion,
    check_occlusion_frame,
    jitter_box,
    jitter_colors,
    occlude,
    occlude_frame_block,
)
from glissando.data.crops import (
    color_window_to_crop,
    crop_and_pose_tensors,
    crop_window,
    pil_window,
    window_bounds,
)
from glissando.data.io import (
    decode_coord,
    open_image,
    read_vector_file,
)
from glissando.data.meshes import cached_canonical_points, point_hierarchy
from glissando.data.nocs_index import build_index
from glissando.data.nocs_layout import CAMERA_MESH_FRAME, IndexOptions, split_layout
from glissando.data.options import DatasetOptions
from glissando.data.schema import SampleError
from glissando.errors import UserError

# --------------------------------------------------------------------------------------------------
# dataset


class NOCSDataset(Dataset):
    """Per-object NOCS samples (a ``torch.utils.data.Dataset``; see :mod:`glissando.data.schema`).

    Args:
        root: dataset root (docs/formats.md 1.1 layout; the synthetic generator writes the same).
        split: one of :data:`SPLITS`.
        image_size: crop side in pixels (square crops, default 128).
        margin: relative margin of the square crop around the mask box (0.1 = 10% larger).
        n_points: canonical points per model (``None`` or 0: no ``points`` key, no mesh needed).
        hierarchy: ``dict(npoints=[...], radii=[...], nsamples=[...])`` to precompute the point
            hierarchy in the worker (:func:`glissando.ops.build_point_hierarchy`), or None.
        categories: keep only these category names (default all six).
        augment: training augmentation on (colour jitter and crop-box jitter; off by default).
        color_jitter: max relative brightness / contrast / saturation change when augmenting.
        box_jitter: max crop-centre shift and relative size change (fractions of the box side).
        mask_background: set every pixel outside the object's visible mask to 0 (black), after
            colour jitter: the paper's input, "images with foreground objects masked".
        occlusion: None or one of ``"top", "bottom", "left", "right", "centre"``: a black block of
            1/3 of the crop's width (left/right/centre) and/or height (top/bottom/centre) is
            blanked in the image and in the visible mask (evaluation's occlusion study).
        occlusion_on: ``"crop"`` (the block is 1/3 of the crop, as above) or ``"image"`` (1/3 of
            the full frame's width / height, drawn on the frame: the crop shows the part of the
            block that falls inside it, possibly nothing).
        spd_filter, use_spd_labels: see the module docstring.
        strict: raise :class:`SampleError` on the first bad file instead of skipping it.
        cache: cache folder override (default ``$GLISSANDO_CACHE`` or ``~/.cache/glissando``).
        num_workers: processes for building the index (default: all cores).
        seed: augmentation seed (combined with the sample index and the epoch counter).
        cache_windows: keep, per object, the decoded colour and instance-mask pixels that any
            (jittered) crop of it can touch, so that PNGs are decoded once per object and
            process instead of once per sample (decoding is most of a sample's cost: ~3.5 ms of
            640x480 PNGs per object). Samples are identical with and without it (tested). Memory
            grows to ~4 bytes per window pixel, about (1 + 3 * box_jitter)^2 crop boxes per
            object and DataLoader worker (the demo's 5,500 objects: ~0.5 GB); for small sets
            trained for many epochs, off by default.
        nocs_maps: add ``nocs`` ``(3, H, W)`` float32, the crop of the frame's NOCS map
            (``<image>_coord.png``) as centred canonical coordinates ``coord - 0.5`` (nearest
            pixel, like the mask), 0 outside the object's visible mask: the dense target of
            ``GlissandoConfig.nocs_head``. A frame without a coord PNG is a bad sample.
    """

    #: The dataset's categories in id order (``category_id`` k names entry k - 1).
    categories = NOCS_CATEGORIES

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        *,
        image_size: int = 128,
        margin: float = 0.1,
        n_points: int | None = 2048,
        hierarchy: dict[str, list] | None = None,
        categories: list[str] | None = None,
        augment: bool = False,
        color_jitter: float = 0.2,
        box_jitter: float = 0.1,
        mask_background: bool = False,
        occlusion: str | None = None,
        occlusion_on: str = "crop",
        spd_filter: bool = True,
        use_spd_labels: bool = True,
        strict: bool = False,
        cache: str | os.PathLike | None = None,
        num_workers: int | None = None,
        progress: bool = True,
        seed: int = 0,
        cache_windows: bool = False,
        nocs_maps: bool = False,
    ):
        occlusion = check_occlusion(occlusion)
        self.occlusion_on = check_occlusion_frame(occlusion_on)
        if image_size < 8:
            raise UserError(f"image_size={image_size} must be at least 8 pixels")
        if categories is not None:
            unknown = set(categories) - set(NOCS_CATEGORIES)
            if unknown:
                raise UserError(
                    f"unknown NOCS categories {sorted(unknown)}; known: "
                    f"{', '.join(NOCS_CATEGORIES)}"
                )
        if hierarchy is not None:
            missing = {"npoints", "radii", "nsamples"} - set(hierarchy)
            if missing:
                raise UserError(
                    f"hierarchy needs keys npoints, radii, nsamples; missing {sorted(missing)}"
                )
        self.root = Path(root)
        self.split = split
        self.image_size = int(image_size)
        self.margin = float(margin)
        self.n_points = int(n_points) if n_points else 0
        self.hierarchy = hierarchy
        self.augment = augment
        self.color_jitter = float(color_jitter)
        self.box_jitter = float(box_jitter)
        self.mask_background = bool(mask_background)
        self.occlusion = occlusion
        self.strict = strict
        self.cache = cache
        self.seed = int(seed)
        self.epoch = 0
        self._points: dict[str, np.ndarray] = {}
        # The hierarchy depends only on the cloud, which is fixed per model: computed once per
        # model and worker, then reused (the dominant cost of a sample otherwise).
        self._hierarchies: dict[str, dict[str, list]] = {}
        self.cache_windows = bool(cache_windows)
        self.nocs_maps = bool(nocs_maps)
        # index -> (colour window as decoded, instance mask window (bool), NOCS-map window as
        # decoded (uint8) or None, window origin (x, y), frame size (W, H)).
        self._windows: dict[int, tuple] = {}
        index = build_index(
            root,
            split,
            IndexOptions(spd_filter=spd_filter, use_spd_labels=use_spd_labels),
            cache=cache,
            num_workers=num_workers,
            progress=progress,
            strict=strict,
        )
        self.problems = list(index["problems"])
        self.dropped = Counter(index["dropped"])
        records = []
        for record in index["instances"]:
            if categories is not None and record["category"] not in categories:
                continue
            if self.n_points and not record["model_exists"]:
                if strict:
                    raise SampleError(f"{self.root / record['model']}: mesh file not found")
                self.dropped["mesh missing (points requested)"] += 1
                continue
            records.append(record)
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def summary(self) -> dict[str, Any]:
        """Counts: instances per category, dropped instances per reason, problems per reason."""
        return {
            "split": self.split,
            "instances": len(self.records),
            "per_category": dict(Counter(r["category"] for r in self.records)),
            "dropped": dict(self.dropped),
            "problems": dict(Counter(p["reason"].split(" (")[0] for p in self.problems)),
        }

    def sample_names(self) -> list[dict[str, Any]]:
        """One ``{"image", "object", "category"}`` per index: the sample's ``image_id``, its
        instance id in the image's mask and its category (:mod:`glissando.data.samples`)."""
        return [
            {"image": r["image"], "object": int(r["instance_id"]), "category": r["category"]}
            for r in self.records
        ]

    def sample_rotations(self) -> tuple[np.ndarray, list[str]]:
        """Every sample's ground-truth rotation from the index, without loading an image:
        ``(N, 3, 3)`` float64, canonical -> camera, and its category, in sample order (the
        pose-balanced sampler's input, `glissando.train.data.pose_balance_weights`)."""
        rotations = np.asarray([r["R"] for r in self.records], dtype=np.float64).reshape(-1, 3, 3)
        return rotations, [r["category"] for r in self.records]

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (call once per epoch when augmenting)."""
        self.epoch = int(epoch)

    def points_of(self, record: dict[str, Any]) -> np.ndarray:
        """The canonical cloud ``(N, 3) float32`` of a record's model (memory + disk cache)."""
        key = record["model"]
        if key not in self._points:
            mesh = self.root / record["model"]
            if record["model"].endswith("_norm.obj"):
                extents = read_vector_file(mesh.with_suffix(".txt"), (3,))
                frame = np.eye(3) / np.linalg.norm(extents)
            else:
                frame = CAMERA_MESH_FRAME
            self._points[key] = cached_canonical_points(
                mesh, self.n_points, frame, cache=self.cache
            )
        return self._points[key]

    def _decode(self, base: Path):
        """The decoded colour, mask and (with ``nocs_maps``, else None) coord PNGs of a frame
        (PIL images), checked to agree in size."""
        color = open_image(f"{base}_color.png")
        if color.mode not in ("RGB", "RGBA", "L"):
            color = color.convert("RGB")
        mask = open_image(f"{base}_mask.png")
        if color.size != mask.size:
            raise SampleError(
                f"{base}_color.png: size {color.size} differs from the mask's {mask.size}"
            )
        coord = None
        if self.nocs_maps:
            coord = open_image(f"{base}_coord.png")
            if coord.size != color.size:
                raise SampleError(
                    f"{base}_coord.png: size {coord.size} differs from the colour image's "
                    f"{color.size}"
                )
        return color, mask, coord

    @staticmethod
    def _instance_pixels(mask_window: np.ndarray, record: dict[str, Any]) -> np.ndarray:
        if mask_window.ndim == 3:  # CAMERA: RGBA, the instance id is in R
            mask_window = mask_window[:, :, 0]
        return mask_window == record["instance_id"]

    def _cached_window(self, index: int, record: dict[str, Any], crop_box: np.ndarray):
        """(colour window, instance-mask window, NOCS-map window or None, ``crop_box`` in window
        coordinates, frame size) from the
        per-object cache, decoding the frame on first use. The cached window covers every box
        that `jitter_box` can make of the unjittered crop box (centre shift <= jitter x side,
        half side <= (1 + jitter) x side / 2), plus the 2-3 pixels `crop_window` adds; where it is
        clipped by the frame, the sampler's zero padding is the same as outside the frame."""
        if index not in self._windows:
            color, mask, coord = self._decode(self.root / record["image"])
            reach = geometry.square_box(np.asarray(record["box"], np.float64), self.margin)
            grow = (1.5 * self.box_jitter if self.augment else 0.0) * (reach[2] - reach[0]) + 1.0
            reach = reach + np.array([-grow, -grow, grow, grow])
            (c0, r0, c1, r1), _ = window_bounds(color.width, color.height, reach)
            region = (c0, r0, max(c1, c0 + 1), max(r1, r0 + 1))
            color_window = np.asarray(color.crop(region))
            visible_window = self._instance_pixels(np.asarray(mask.crop(region)), record)
            coord_window = None if coord is None else np.asarray(coord.crop(region))
            origin = np.array([c0, r0, c0, r0], float)
            self._windows[index] = (color_window, visible_window, coord_window, origin, color.size)
        color_window, visible_window, coord_window, origin, frame_size = self._windows[index]
        window, shifted = crop_window(color_window, crop_box - origin)
        visible, _ = crop_window(visible_window, crop_box - origin)
        coord = None if coord_window is None else crop_window(coord_window, crop_box - origin)[0]
        return window, visible, coord, shifted, frame_size

    @staticmethod
    def _nocs_crop(coord_window: np.ndarray, shifted: np.ndarray, size, base: Path) -> np.ndarray:
        """``(3, H, W)`` float32 centred canonical coordinates of the crop (every pixel; the
        caller zeroes those off the visible mask). Sampled at the nearest pixel, as the mask is,
        so that no coordinate is blended with the background's or another object's; mask and
        map come from the same window and box, so they agree pixel for pixel."""
        # Nearest sampling first, on the PNG's bytes, then decode only the crop's pixels.
        crop = geometry.crop_and_resize(coord_window, shifted, size, order=0)
        coord = decode_coord(crop, f"{base}_coord.png") - np.float32(0.5)
        return np.ascontiguousarray(coord.transpose(2, 0, 1))

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        record = self.records[index]
        base = self.root / record["image"]
        rng = np.random.default_rng((self.seed, self.epoch, index)) if self.augment else None
        box = np.asarray(record["box"], dtype=np.float64)
        crop_box = geometry.square_box(box, self.margin)
        if rng is not None and self.box_jitter > 0:
            crop_box = jitter_box(crop_box, rng, self.box_jitter)
        size = (self.image_size, self.image_size)
        if self.cache_windows:
            window, visible_window, coord_window, shifted, frame_size = self._cached_window(
                index, record, crop_box
            )
        else:
            color, mask, coord = self._decode(base)
            frame_size = color.size
            # Only the window around the crop box is converted from the decoded PNGs (fast
            # path); the result equals geometry.crop_and_resize on the full frame (tested).
            window, shifted = pil_window(color, crop_box)
            mask_window, _ = pil_window(mask, crop_box)
            visible_window = self._instance_pixels(mask_window, record)
            coord_window = None if coord is None else pil_window(coord, crop_box)[0]
        image = color_window_to_crop(window, shifted, size, f"{base}_color.png")
        visible = geometry.crop_and_resize(visible_window, shifted, size, order=0).astype(
            np.float32
        )
        if rng is not None and self.color_jitter > 0:
            image = jitter_colors(image, rng, self.color_jitter)
        if self.mask_background:
            image = image * visible[:, :, None]
        if self.occlusion is not None and self.occlusion_on == "image":
            occlude_frame_block(image, visible, crop_box, frame_size, self.occlusion)
        elif self.occlusion is not None:
            occlude(image, visible, self.occlusion)
        K_crop = geometry.crop_intrinsics(np.asarray(record["K"]), crop_box, size)
        sample: dict[str, Any] = {
            **crop_and_pose_tensors(image, K_crop, record),
            "category": record["category"],
            "category_id": int(record["class_id"]),
            "instance_id": record["model_key"],
            "symmetric": bool(record["symmetric"]),
            "handle_visible": bool(record["handle_visible"]),
            "image_id": record["image"],
            "crop_box": torch.from_numpy(np.asarray(crop_box, dtype=np.float32)),
            "mask": torch.from_numpy(visible),
        }
        if coord_window is not None:
            nocs = self._nocs_crop(coord_window, shifted, size, base) * visible[None]
            sample["nocs"] = torch.from_numpy(nocs)
        if self.n_points:
            points = self.points_of(record)
            sample["points"] = torch.from_numpy(points)
            if self.hierarchy is not None:
                if record["model"] not in self._hierarchies:
                    self._hierarchies[record["model"]] = point_hierarchy(points, self.hierarchy)
                sample["hierarchy"] = self._hierarchies[record["model"]]
        return sample


def build_nocs_dataset(root: Path, split: str, options: DatasetOptions) -> NOCSDataset:
    """The registry's NOCS builder (:mod:`glissando.data.registry`): every option is honoured
    (``training_filters`` is ``spd_filter``); crops are square (``image_size`` must be)."""
    split_layout(split)
    side = options.square_side("nocs", 128)
    return NOCSDataset(
        root,
        split,
        image_size=side,
        n_points=options.num_points,
        hierarchy=options.hierarchy,
        categories=None if options.categories is None else list(options.categories),
        augment=options.augment,
        mask_background=options.mask_background,
        occlusion=options.occlusion,
        occlusion_on=options.occlusion_on,
        cache_windows=options.cache_windows,
        spd_filter=options.training_filters,
        nocs_maps=options.nocs_maps,
    )
