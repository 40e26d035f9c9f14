"""Pix3D loader (docs/formats.md, "Pix3D"): ``pix3d.json`` and the Mesh R-CNN S1 / S2 splits.

Splits (:data:`SPLITS`, the names the registry's builder takes) and their files in the dataset
root: ``s1_train``, ``s1_test``, ``s2_train``, ``s2_test`` are the Mesh R-CNN split files
``pix3d_s1_train.json`` ... (COCO style; an image of a split file selects the ``pix3d.json``
entry whose ``img`` equals its ``file_name``), downloaded from :data:`SPLIT_URL`; ``all`` is the
whole of ``pix3d.json``. S1 splits the images at random (a model may be in both halves); S2's
train and test models are disjoint.

Frames and pose:

- Pix3D's camera: ``Xc = rot_mat @ X + trans_mat``, ``u = -f Xc_x / Xc_z + W/2``,
  ``v = -f Xc_y / Xc_z + H/2`` with ``f = focal_length / 32 * W`` (focal length in mm, sensor
  width 32 mm). In OpenCV terms ``F = diag(-1, -1, 1)`` maps Pix3D's camera to ours.
- Pix3D's model frame has +x left, +y up, +z inward; models are centred with bbox diagonal 1. Our
  canonical frame (NOCS-like: +x right, +y up, +z towards the viewer of the front) is
  ``x_can = G @ X`` with ``G = diag(-1, 1, -1)``, a rotation by 180 degrees about +y (proper, so
  R stays a rotation). Canonical clouds are sampled from the model with this map.
- Hence ``R = F @ rot_mat @ G^T``, ``t = F @ trans_mat`` (metres as stored), ``s = 1`` (the model's
  diagonal) and ``x_cam = s R x_can + t``.
- Intrinsics ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]`` with ``cx = W/2 - 0.5``,
  ``cy = H/2 - 0.5``: Pix3D's ``W/2`` is the image centre in continuous (edge) coordinates, which
  is ``(W - 1) / 2`` in the project's pixel-centre convention.

Crops are 256 wide and 192 high by default (``image_size=(H, W) = (192, 256)``): the mask box
enlarged by ``margin`` and grown to the crop's aspect ratio, with ``K_crop``. The two known-bad
samples (masks that do not match) are skipped. Category ids follow the Mesh R-CNN split files
(bed 1 ... wardrobe 9).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from glissando import geometry
from glissando.categories import PIX3D_CATEGORIES, category_id
from glissando.data.augment import check_occlusion, occlude
from glissando.data.crops import (
    aspect_box,
    crop_and_pose_tensors,
    crop_and_resize_mask,
    crop_and_resize_u8,
)
from glissando.data.io import read_color, read_image_array
from glissando.data.meshes import cached_canonical_points, point_hierarchy
from glissando.data.options import DatasetOptions, unknown_split
from glissando.data.schema import SampleError, raise_first_problem
from glissando.errors import UserError

#: Split name -> split file in the dataset root (None: every entry of ``pix3d.json``).
SPLITS: dict[str, str | None] = {
    "s1_train": "pix3d_s1_train.json",
    "s1_test": "pix3d_s1_test.json",
    "s2_train": "pix3d_s2_train.json",
    "s2_test": "pix3d_s2_test.json",
    "all": None,
}
#: Where the Mesh R-CNN split files are published (``{name}``: a file name of :data:`SPLITS`).
SPLIT_URL = "https://dl.fbaipublicfiles.com/meshrcnn/pix3d/{name}"
#: Samples whose masks do not match the image (docs/formats.md, "Pix3D"): always skipped.
BAD_SAMPLES = frozenset({"img/table/1749.jpg", "img/table/0045.png"})
#: Pix3D camera -> OpenCV camera.
CAMERA_FLIP = np.diag([-1.0, -1.0, 1.0])
#: Pix3D model frame -> canonical frame (180 degrees about y).
MODEL_TO_CANONICAL = np.diag([-1.0, 1.0, -1.0])


def split_file(root: str | os.PathLike, split: str) -> Path | None:
    """The split file of ``split`` under ``root`` (None for ``all``).

    Raises ``UserError`` listing the valid names for an unknown split, and naming the path and
    its download address when the file is missing.
    """
    if split not in SPLITS:
        raise unknown_split("Pix3D", split, SPLITS)
    name = SPLITS[split]
    if name is None:
        return None
    path = Path(root) / name
    if not path.is_file():
        raise UserError(
            f"{path}: split file of Pix3D split {split!r} not found; the S1 / S2 split files "
            f"come from Mesh R-CNN ({SPLIT_URL.format(name=name)}): put it in the dataset root "
            "beside pix3d.json"
        )
    return path


def pix3d_pose(entry: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """``(R (3, 3), t (3,), s, K (3, 3))`` in the project's convention from a pix3d.json entry."""
    rot = np.asarray(entry["rot_mat"], dtype=np.float64).reshape(3, 3)
    trans = np.asarray(entry["trans_mat"], dtype=np.float64).reshape(3)
    width, height = (float(v) for v in entry["img_size"])
    f = float(entry["focal_length"]) / 32.0 * width
    R = CAMERA_FLIP @ rot @ MODEL_TO_CANONICAL.T
    t = CAMERA_FLIP @ trans
    K = np.array([[f, 0.0, width / 2 - 0.5], [0.0, f, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    return R, t, 1.0, K


def read_binary_mask(path: str | os.PathLike) -> np.ndarray:
    """A Pix3D mask PNG (grayscale, object > 127) as ``(H, W) bool``."""
    array = read_image_array(path)
    if array.ndim == 3:
        array = array[:, :, 0]
    return array > 127


#: The numeric fields of a pix3d.json entry that poses and crops are read from: shape, meaning.
_NUMERIC_FIELDS = {
    "rot_mat": ((3, 3), "a 3x3 rotation matrix"),
    "trans_mat": ((3,), "3 numbers (the translation)"),
    "img_size": ((2,), "[W, H] in pixels"),
    "focal_length": ((), "a number (mm, 32 mm sensor width)"),
    "bbox": ((4,), "[x0, y0, x1, y1] in pixels"),
}


def _check_entry(entry: Any) -> None:
    """Raise ``ValueError`` naming the field of a pix3d.json entry that is missing or is not of
    the expected kind (the message of an entry problem)."""
    if not isinstance(entry, dict):
        raise ValueError(f"expected an object with img, mask, model, ..., got {entry!r:.60}")
    for key in ("img", "mask", "model", "category", *_NUMERIC_FIELDS):
        if key not in entry:
            raise ValueError(f"missing field '{key}'")
    values = {}
    for key, (shape, what) in _NUMERIC_FIELDS.items():
        try:
            values[key] = np.asarray(entry[key], dtype=np.float64)
        except (TypeError, ValueError):
            values[key] = None
        value = values[key]
        # Non-finite poses are reported as degenerate poses, named by their image (below).
        if (
            value is None
            or value.shape != shape
            or not (key in ("rot_mat", "trans_mat") or np.all(np.isfinite(value)))
        ):
            raise ValueError(f"'{key}' must be {what}, got {entry[key]!r:.60}")
    if not (np.all(values["img_size"] >= 1) and values["focal_length"] > 0):
        raise ValueError(
            f"'img_size' must be positive and 'focal_length' > 0, got {entry['img_size']!r} "
            f"and {entry['focal_length']!r}"
        )


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError) as err:
        raise SampleError(f"{path}: not valid JSON ({err})") from err


def index_pix3d(
    root: str | os.PathLike, split: str = "all", check_files: bool = True
) -> dict[str, Any]:
    """Entries of ``pix3d.json`` in ``split`` (one of :data:`SPLITS`), with poses.

    Returns ``{"instances": [record], "problems": [{"file", "reason"}], "dropped": {...}}``;
    a record holds ``image`` (the ``img`` path), ``mask``, ``model``, ``category``,
    ``category_id``, ``R``, ``t``, ``s``, ``K``, ``img_size``, ``bbox`` (pixel-edge xyxy).
    Never raises on a bad entry (it becomes a problem); an unknown split, a missing split file or
    a missing or malformed ``pix3d.json`` raises ``UserError`` naming the file.
    """
    root = Path(root)
    path = split_file(root, split)
    try:
        entries = _load_json(root / "pix3d.json")
        if not isinstance(entries, list):
            raise SampleError(f"{root / 'pix3d.json'}: expected a list of entries")
        wanted = None
        if path is not None:
            try:
                wanted = {image["file_name"] for image in _load_json(path)["images"]}
            except (KeyError, TypeError) as err:
                raise SampleError(f"{path}: not a COCO-style split file ({err})") from err
    except SampleError as err:
        raise UserError(str(err)) from err
    instances, problems, dropped = [], [], Counter()
    for number, entry in enumerate(entries):
        try:
            _check_entry(entry)
            for key in ("img", "mask", "model"):
                if not isinstance(entry[key], str) or not entry[key]:
                    raise ValueError(f"'{key}' must be a file path, got {entry[key]!r}")
            image = entry["img"]
            if wanted is not None and image not in wanted:
                continue
            if image in BAD_SAMPLES:
                dropped["known bad sample (mask does not match)"] += 1
                continue
            R, t, s, K = pix3d_pose(entry)
            category = entry["category"]
            if category not in PIX3D_CATEGORIES:
                raise ValueError(
                    f"category {category!r} is not a Pix3D category ({', '.join(PIX3D_CATEGORIES)})"
                )
            record = {
                "image": image,
                "mask": entry["mask"],
                "model": entry["model"],
                "category": category,
                "category_id": category_id(PIX3D_CATEGORIES, category),
                "R": R.tolist(),
                "t": t.tolist(),
                "s": s,
                "K": K.tolist(),
                "img_size": [int(v) for v in entry["img_size"]],
                "bbox": [
                    float(entry["bbox"][0]) - 0.5,
                    float(entry["bbox"][1]) - 0.5,
                    float(entry["bbox"][2]) + 0.5,
                    float(entry["bbox"][3]) + 0.5,
                ],
                "truncated": bool(entry.get("truncated", False)),
                "occluded": bool(entry.get("occluded", False)),
            }
        except (KeyError, TypeError, ValueError, IndexError) as err:
            problems.append(
                {
                    "file": f"pix3d.json[{number}]",
                    "reason": f"malformed entry: {err}"
                    if isinstance(err, ValueError)
                    else f"malformed entry ({type(err).__name__}: {err})",
                }
            )
            continue
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0):
            problems.append(
                {"file": image, "reason": "degenerate pose (non-finite or behind the camera)"}
            )
            continue
        if check_files:
            missing = [
                name
                for name in (record["image"], record["mask"], record["model"])
                if not (root / name).is_file()
            ]
            if missing:
                for name in missing:
                    problems.append({"file": name, "reason": "file not found"})
                continue
        instances.append(record)
    return {"instances": instances, "problems": problems, "dropped": dict(dropped)}


class Pix3DDataset(Dataset):
    """Per-object Pix3D samples in the common schema (:mod:`glissando.data.schema`).

    Args:
        root: folder with ``pix3d.json``, ``img/``, ``mask/``, ``model/`` (and the split files).
        split: one of :data:`SPLITS` (module docstring).
        image_size: ``(H, W)`` of the crop, as ``GlissandoConfig.image_size`` (default
            ``(192, 256)``: 256 wide, 192 high), or one int for square crops.
        margin: relative margin around the mask box.
        n_points: canonical points per model (default 10,000; 0 = no ``points``).
        categories: keep only these categories.
        cache: cache folder override for the sampled clouds.
        hierarchy: as in :class:`glissando.data.nocs.NOCSDataset`.
        mask_background: pixels outside the object mask set to 0 (the paper's masked input).
        occlusion: None or a block position of :func:`glissando.data.augment.occlude` (the
            occlusion study), blanked in the image and the mask after masking.
    """

    #: The dataset's categories in id order (``category_id`` k names entry k - 1).
    categories = PIX3D_CATEGORIES

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        *,
        image_size: int | tuple[int, int] = (192, 256),
        margin: float = 0.1,
        n_points: int = 10000,
        categories: list[str] | None = None,
        cache: str | os.PathLike | None = None,
        hierarchy: dict[str, list] | None = None,
        strict: bool = False,
        mask_background: bool = False,
        occlusion: str | None = None,
    ):
        self.root = Path(root)
        self.split = split
        self.mask_background = bool(mask_background)
        self.occlusion = check_occlusion(occlusion)
        if categories is not None:
            unknown = sorted(set(categories) - set(PIX3D_CATEGORIES))
            if unknown:
                raise UserError(
                    f"unknown Pix3D categories {unknown}; known: {', '.join(PIX3D_CATEGORIES)}"
                )
        index = index_pix3d(root, split)
        if strict:
            raise_first_problem(self.root, index["problems"])
        self.problems = index["problems"]
        self.dropped = Counter(index["dropped"])
        self.records = [
            r for r in index["instances"] if categories is None or r["category"] in categories
        ]
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        if len(image_size) != 2 or min(image_size) < 8:
            raise UserError(f"image_size={image_size}: expected (H, W) of at least 8 pixels")
        # Stored as (W, H), the order of glissando.geometry's out_size.
        self.image_size = (int(image_size[1]), int(image_size[0]))
        self.margin = float(margin)
        self.n_points = int(n_points)
        self.cache = cache
        self.hierarchy = hierarchy
        self._points: dict[str, np.ndarray] = {}
        self._hierarchies: dict[str, dict[str, list]] = {}

    def __len__(self) -> int:
        return len(self.records)

    def summary(self) -> dict[str, Any]:
        """Counts per category, dropped samples and problems per reason."""
        return {
            "split": self.split,
            "instances": len(self.records),
            "per_category": dict(Counter(r["category"] for r in self.records)),
            "dropped": dict(self.dropped),
            "problems": dict(Counter(p["reason"] for p in self.problems)),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        record = self.records[index]
        color = read_color(self.root / record["image"])
        mask = read_binary_mask(self.root / record["mask"])
        if color.shape[:2] != mask.shape:
            raise SampleError(
                f"{self.root / record['mask']}: mask {mask.shape} does not match "
                f"the image {color.shape[:2]}"
            )
        if not mask.any():
            raise SampleError(f"{self.root / record['mask']}: empty mask")
        width, height = self.image_size
        box = aspect_box(geometry.mask_box(mask), self.margin, width / height)
        image = crop_and_resize_u8(color, box, self.image_size)
        visible = crop_and_resize_mask(mask, box, self.image_size)
        if self.mask_background:
            image = image * visible[:, :, None]
        if self.occlusion is not None:
            occlude(image, visible, self.occlusion)
        K_crop = geometry.crop_intrinsics(np.asarray(record["K"]), box, self.image_size)
        sample: dict[str, Any] = {
            **crop_and_pose_tensors(image, K_crop, record),
            "category": record["category"],
            "category_id": int(record["category_id"]),
            "instance_id": record["model"],
            "symmetric": False,
            "handle_visible": True,
            "image_id": record["image"],
            "crop_box": torch.from_numpy(box.astype(np.float32)),
            "mask": torch.from_numpy(visible),
        }
        if self.n_points:
            key = record["model"]
            if key not in self._points:
                self._points[key] = cached_canonical_points(
                    self.root / key, self.n_points, MODEL_TO_CANONICAL, cache=self.cache
                )
            sample["points"] = torch.from_numpy(self._points[key])
            if self.hierarchy is not None:  # fixed per model: computed once per worker
                if key not in self._hierarchies:
                    self._hierarchies[key] = point_hierarchy(self._points[key], self.hierarchy)
                sample["hierarchy"] = self._hierarchies[key]
        return sample


def build_pix3d_dataset(root: Path, split: str, options: DatasetOptions) -> Pix3DDataset:
    """The registry's Pix3D builder (:mod:`glissando.data.registry`). Refuses ``augment`` and
    ``cache_windows``, which this loader does not implement."""
    options.refuse(
        "pix3d",
        supported=(
            "image_size",
            "num_points",
            "categories",
            "occlusion",
            "mask_background",
            "hierarchy",
            "training_filters",  # none here: what the loader leaves out are bad samples
        ),
        why={
            "augment": "the Pix3D loader has no augmentation; set data.augment=false",
            "cache_windows": "only the NOCS loader caches decoded windows; set "
            "data.cache_windows=false",
            "nocs_maps": "Pix3D has no NOCS maps to train a dense head on; set "
            "model.nocs_head=false",
        },
    )
    split_file(root, split)
    return Pix3DDataset(
        root,
        split,
        image_size=options.image_size or (192, 256),
        n_points=options.num_points,
        categories=None if options.categories is None else list(options.categories),
        hierarchy=options.hierarchy,
        mask_background=options.mask_background,
        occlusion=options.occlusion,
    )
