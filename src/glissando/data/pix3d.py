"""Pix3D loader (FORMATS section 2): ``pix3d.json`` plus optional Mesh R-CNN S1/S2 split files.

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

from glissando.data.io import read_color
from glissando.data.meshes import cached_canonical_points
from glissando.data.schema import SampleError, raise_first_problem

PIX3D_CATEGORIES = ("bed", "bookcase", "chair", "desk", "misc", "sofa", "table", "tool", "wardrobe")
#: Samples whose masks do not match the image (FORMATS 2): always skipped.
BAD_SAMPLES = frozenset({"img/table/1749.jpg", "img/table/0045.png"})
#: Pix3D camera -> OpenCV camera.
CAMERA_FLIP = np.diag([-1.0, -1.0, 1.0])
#: Pix3D model frame -> canonical frame (180 degrees about y).
MODEL_TO_CANONICAL = np.diag([-1.0, 1.0, -1.0])

try:
    from torch.utils.data import Dataset as _TorchDataset
except ImportError:  # pragma: no cover
    _TorchDataset = object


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
    from glissando.data.io import _open_png

    array = _open_png(path)
    if array.ndim == 3:
        array = array[:, :, 0]
    return array > 127


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as err:
        raise SampleError(f"{path}: file not found") from err
    except (OSError, ValueError) as err:
        raise SampleError(f"{path}: not valid JSON ({err})") from err


def index_pix3d(
    root: str | os.PathLike,
    split_file: str | os.PathLike | None = None,
    check_files: bool = True,
) -> dict[str, Any]:
    """Entries of ``pix3d.json`` (optionally restricted to a Mesh R-CNN split file), with poses.

    Returns ``{"instances": [record], "problems": [{"file", "reason"}], "dropped": {...}}``;
    a record holds ``image`` (the ``img`` path), ``mask``, ``model``, ``category``,
    ``category_id``, ``R``, ``t``, ``s``, ``K``, ``img_size``, ``bbox`` (pixel-edge xyxy).
    Never raises on a bad entry (it becomes a problem); a missing ``pix3d.json`` raises
    :class:`SampleError`.
    """
    root = Path(root)
    entries = _load_json(root / "pix3d.json")
    if not isinstance(entries, list):
        raise SampleError(f"{root / 'pix3d.json'}: expected a list of entries")
    wanted = None
    if split_file is not None:
        split = _load_json(Path(split_file))
        try:
            wanted = {image["file_name"] for image in split["images"]}
        except (KeyError, TypeError) as err:
            raise SampleError(f"{split_file}: not a COCO-style split file ({err})") from err
    instances, problems, dropped = [], [], Counter()
    for number, entry in enumerate(entries):
        try:
            image = entry["img"]
            if wanted is not None and image not in wanted:
                continue
            if image in BAD_SAMPLES:
                dropped["known bad sample (mask does not match)"] += 1
                continue
            R, t, s, K = pix3d_pose(entry)
            category = entry["category"]
            record = {
                "image": image,
                "mask": entry["mask"],
                "model": entry["model"],
                "category": category,
                "category_id": PIX3D_CATEGORIES.index(category) + 1
                if category in PIX3D_CATEGORIES
                else 0,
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
                    "reason": f"malformed entry ({type(err).__name__}: {err})",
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


class Pix3DDataset(_TorchDataset):
    """Per-object Pix3D samples in the common schema (:mod:`glissando.data.schema`).

    Args:
        root: folder with ``pix3d.json``, ``img/``, ``mask/``, ``model/``.
        split_file: optional Mesh R-CNN ``pix3d_s{1,2}_{train,test}.json``.
        image_size: ``(H, W)`` of the crop, as ``GlissandoConfig.image_size`` (default
            ``(192, 256)``: 256 wide, 192 high), or one int for square crops.
        margin: relative margin around the mask box.
        n_points: canonical points per model (default 10,000; 0 = no ``points``).
        categories: keep only these categories.
        cache: cache folder override for the sampled clouds.
        hierarchy: as in :class:`glissando.data.nocs.NOCSDataset`.
        mask_background: pixels outside the object mask set to 0 (the paper's masked input).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split_file: str | os.PathLike | None = None,
        *,
        image_size: int | tuple[int, int] = (192, 256),
        margin: float = 0.1,
        n_points: int = 10000,
        categories: list[str] | None = None,
        cache: str | os.PathLike | None = None,
        hierarchy: dict[str, list] | None = None,
        strict: bool = False,
        mask_background: bool = False,
    ):
        self.root = Path(root)
        self.mask_background = bool(mask_background)
        index = index_pix3d(root, split_file)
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
            from glissando.errors import UserError

            raise UserError(f"image_size={image_size}: expected (H, W) of at least 8 pixels")
        # Stored as (W, H), the order of glissando.geometry's out_size.
        self.image_size = (int(image_size[1]), int(image_size[0]))
        self.margin = float(margin)
        self.n_points = int(n_points)
        self.cache = cache
        from glissando.data.nocs import _hierarchy_or_none

        self.hierarchy = _hierarchy_or_none(hierarchy)
        self._points: dict[str, np.ndarray] = {}
        self._hierarchies: dict[str, dict[str, list]] = {}

    def __len__(self) -> int:
        return len(self.records)

    def summary(self) -> dict[str, Any]:
        """Counts per category, dropped samples and problems per reason."""
        return {
            "instances": len(self.records),
            "per_category": dict(Counter(r["category"] for r in self.records)),
            "dropped": dict(self.dropped),
            "problems": dict(Counter(p["reason"] for p in self.problems)),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        from glissando import geometry
        from glissando.data.crops import aspect_box
        from glissando.data.nocs import (
            crop_and_pose_tensors,
            crop_and_resize_mask,
            crop_and_resize_u8,
            point_hierarchy,
        )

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
