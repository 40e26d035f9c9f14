"""Objectron loader: per-frame ``tf.Example`` records (docs/formats.md, "Objectron"), pose and
size only.

Splits (:data:`SPLITS`): ``train`` and ``test`` are the record files whose names hold
``_train-`` / ``_test-`` (Objectron's ``v1/records_shuffled/<class>/<class>_{train,test}-*``,
from :data:`RECORDS_SOURCE`), found anywhere under the root; ``all`` is every record file
(those two plus any ``*.tfrecord``). The category is the record file's folder name.

Conversions (documented here because the dataset's conventions differ from ours):

- Camera frame: Objectron's is OpenGL style (x right, y up, looking down -z); ours is OpenCV.
  ``F = diag(1, -1, -1)`` maps one to the other: ``R = F @ R_gl``, ``t = F @ t_gl``.
- Object frame and scale: box keypoints are ``R_gl (S * kp) + t_gl`` with ``kp`` the unit-box
  corners (+-0.5) and ``S`` the metric box size (``object/scale``). Our canonical frame has
  bbox diagonal 1, so ``s = ||S||`` and a corner's canonical coordinates are ``S * kp / s``;
  ``extents = S / s`` is returned with each sample.
- Intrinsics: ``camera/intrinsics`` (row major) refer to the raw 1920x1440 landscape sensor. For a
  portrait record image (width < height) the axes are swapped and everything is scaled by
  ``width / 1440`` (1/3 for 480x640): ``fx' = fy * k, fy' = fx * k, cx' = cy * k, cy' = cx * k``;
  a landscape image is only scaled by ``width / 1920``.
- ``point_2d`` holds x, y normalised to [0, 1] from the image's top-left corner (edges), so the
  pixel (centre convention) is ``u = x * W - 0.5``, ``v = y * H - 0.5``. :func:`decode_frame`
  reports, per instance, the RMS distance between ``point_2d`` and the projection of the
  converted pose with the converted intrinsics (``reprojection_px``), so that a dataset whose
  conventions differ is caught, not silently mis-read.

There are no CAD shapes: samples have no ``points`` key (shape loss off).
"""

from __future__ import annotations

import io
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from glissando import geometry
from glissando.categories import OBJECTRON_CATEGORIES, OBJECTRON_SYMMETRIC, category_id
from glissando.data.augment import check_occlusion, occlude
from glissando.data.crops import crop_and_resize_u8
from glissando.data.options import DatasetOptions, unknown_split
from glissando.data.schema import SampleError, raise_first_problem
from glissando.data.tfrecord import (
    RecordError,
    iter_tfrecord,
    make_example,
    parse_example,
    read_record_at,
    write_tfrecord,
)
from glissando.errors import UserError

__all__ = [
    "ObjectronDataset",
    "decode_frame",
    "make_frame_example",
    "write_tfrecord",
    "UNIT_BOX",
]

#: Split names; ``all`` is every record file under the root.
SPLITS = ("train", "test", "all")
#: Where the record files come from.
RECORDS_SOURCE = (
    "the Objectron dataset's v1/records_shuffled/<class>/ folders "
    "(https://github.com/google-research-datasets/Objectron)"
)
GL_TO_CV = np.diag([1.0, -1.0, -1.0])
#: Keypoint 0 = centre, 1..8 = corners of the unit box in Objectron's order.
UNIT_BOX = np.array(
    [[0, 0, 0]] + [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)],
    dtype=np.float64,
)
RAW_SENSOR = (1920, 1440)


def record_intrinsics(raw: np.ndarray, width: int, height: int) -> np.ndarray:
    """Intrinsics ``(3, 3)`` of the stored image from the raw landscape-sensor ``raw (3, 3)``."""
    raw = np.asarray(raw, dtype=np.float64).reshape(3, 3)
    fx, fy, cx, cy = raw[0, 0], raw[1, 1], raw[0, 2], raw[1, 2]
    if width < height:
        k = width / RAW_SENSOR[1]
        fx, fy, cx, cy = fy * k, fx * k, cy * k, cx * k
    else:
        k = width / RAW_SENSOR[0]
        fx, fy, cx, cy = fx * k, fy * k, cx * k, cy * k
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _get(features: dict[str, Any], name: str, path: str) -> Any:
    if name not in features:
        raise SampleError(f"{path}: feature {name!r} missing")
    return features[name]


def decode_frame(data: bytes, path: str = "<record>", decode_image: bool = True) -> dict[str, Any]:
    """Decode one Objectron frame record.

    Returns ``{"image": (H, W, 3) uint8 or None, "width", "height", "K": (3, 3),
    "instances": [{"R", "t", "s", "extents", "keypoints_2d" (9, 2) pixels, "name",
    "visibility", "reprojection_px"}]}`` in the project's conventions (module docstring).
    Raises :class:`SampleError` on a malformed record.
    """
    try:
        features = parse_example(data)
    except Exception as err:  # protobuf's DecodeError and friends
        raise SampleError(f"{path}: not a tf.Example ({type(err).__name__}: {err})") from err
    try:
        width = int(_get(features, "image/width", path)[0])
        height = int(_get(features, "image/height", path)[0])
        count = int(_get(features, "instance_num", path)[0])
        raw_K = _get(features, "camera/intrinsics", path)
        orientation = np.asarray(_get(features, "object/orientation", path), np.float64)
        translation = np.asarray(_get(features, "object/translation", path), np.float64)
        scale = np.asarray(_get(features, "object/scale", path), np.float64)
        point_2d = np.asarray(features.get("point_2d", np.zeros(0)), np.float64)
        names = [n.decode("utf-8", "replace") for n in features.get("object/name", [])]
        visibility = np.asarray(features.get("object/visibility", np.ones(count)), np.float64)
        orientation = orientation.reshape(count, 3, 3)
        translation = translation.reshape(count, 3)
        scale = scale.reshape(count, 3)
        point_2d = point_2d.reshape(count, 9, 3) if point_2d.size else None
    except (IndexError, ValueError) as err:
        raise SampleError(f"{path}: malformed Objectron features ({err})") from err
    K = record_intrinsics(raw_K, width, height)
    image = None
    if decode_image:
        from PIL import Image

        try:
            with Image.open(io.BytesIO(_get(features, "image/encoded", path)[0])) as im:
                image = np.asarray(im.convert("RGB"))
        except (OSError, ValueError, IndexError) as err:
            raise SampleError(f"{path}: cannot decode image/encoded ({err})") from err
        if image.shape[:2] != (height, width):
            raise SampleError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]}, features say {width}x{height}"
            )
    instances = []
    for i in range(count):
        R = GL_TO_CV @ orientation[i]
        t = GL_TO_CV @ translation[i]
        s = float(np.linalg.norm(scale[i]))
        if not (s > 0 and np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise SampleError(f"{path}: instance {i} has a degenerate pose or zero scale")
        extents = scale[i] / s
        corners_cam = s * (UNIT_BOX * extents) @ R.T + t
        projected = corners_cam @ K.T
        projected = projected[:, :2] / projected[:, 2:3]
        reproj = float("nan")
        if point_2d is not None:
            stored = point_2d[i, :, :2] * np.array([width, height]) - 0.5
            reproj = float(np.sqrt(np.mean(np.sum((stored - projected) ** 2, axis=1))))
            keypoints = stored
        else:
            keypoints = projected
        instances.append(
            {
                "R": R,
                "t": t,
                "s": s,
                "extents": extents,
                "keypoints_2d": keypoints,
                "name": names[i] if i < len(names) else "",
                "visibility": float(visibility[i]) if i < visibility.size else 1.0,
                "reprojection_px": reproj,
            }
        )
    return {"image": image, "width": width, "height": height, "K": K, "instances": instances}


def make_frame_example(
    image_png: bytes,
    width: int,
    height: int,
    raw_intrinsics: np.ndarray,
    rotations_gl: np.ndarray,
    translations_gl: np.ndarray,
    scales: np.ndarray,
    point_2d: np.ndarray,
    point_3d: np.ndarray,
    names: list[str],
) -> bytes:
    """Serialize one frame in the Objectron record layout (the writer used by tests/tools).

    Args: the encoded image, its size, the raw 3x3 intrinsics, per instance ``(n, 3, 3)``
    OpenGL-camera rotations, ``(n, 3)`` translations, ``(n, 3)`` sizes, ``(n, 9, 3)`` point_2d
    (normalised x, y and depth), ``(n, 9, 3)`` point_3d, and the instance names.
    """
    n = len(names)
    return make_example(
        {
            "image/encoded": image_png,
            "image/width": [width],
            "image/height": [height],
            "instance_num": [n],
            "point_num": [9] * n,
            "point_2d": np.asarray(point_2d, np.float32),
            "point_3d": np.asarray(point_3d, np.float32),
            "camera/intrinsics": np.asarray(raw_intrinsics, np.float32),
            "object/name": list(names),
            "object/orientation": np.asarray(rotations_gl, np.float32),
            "object/translation": np.asarray(translations_gl, np.float32),
            "object/scale": np.asarray(scales, np.float32),
            "object/visibility": np.ones(n, np.float32),
        }
    )


def record_files(root: str | os.PathLike) -> list[Path]:
    """Record files under ``root`` (any file whose name contains ``_train-`` / ``_test-`` or ends
    in ``.tfrecord``), sorted."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(
        p
        for p in root.rglob("*")
        if p.is_file() and ("_train-" in p.name or "_test-" in p.name or p.suffix == ".tfrecord")
    )


def split_record_files(root: str | os.PathLike, split: str) -> list[Path]:
    """The record files of ``split`` under ``root`` (module docstring), sorted.

    Raises ``UserError`` listing the valid names for an unknown split, and naming the root, the
    file names looked for and their source when there is none.
    """
    if split not in SPLITS:
        raise unknown_split("Objectron", split, SPLITS)
    files = record_files(root)
    if split != "all":
        files = [p for p in files if f"_{split}-" in p.name]
    if not files:
        wanted = "*.tfrecord or *_train-* / *_test-*" if split == "all" else f"*_{split}-*"
        raise UserError(
            f"{root}: no Objectron record files ({wanted}) of split {split!r}; they come from "
            f"{RECORDS_SOURCE}"
        )
    return files


def index_objectron(
    root: str | os.PathLike, split: str = "all", max_reprojection_px: float = 5.0
) -> dict[str, Any]:
    """Scan the record files of ``split``: ``{"instances": [{"file", "offset", "instance",
    "category", "R", "t", "s", "K", "extents"}], "problems": [{"file", "reason"}], "dropped": {}}``
    (never raises on a bad file; :func:`split_record_files` raises on a split without files)."""
    root = Path(root)
    instances, problems, dropped = [], [], Counter()
    for path in split_record_files(root, split):
        rel = str(path.relative_to(root)) if path != root else path.name
        category = path.parent.name if path.parent.name in OBJECTRON_CATEGORIES else ""
        try:
            for offset, data in iter_tfrecord(path):
                try:
                    frame = decode_frame(data, f"{path}@{offset}", decode_image=False)
                except SampleError as err:
                    problems.append(
                        {"file": f"{rel}@{offset}", "reason": str(err).split(": ", 1)[-1]}
                    )
                    continue
                for k, inst in enumerate(frame["instances"]):
                    if inst["reprojection_px"] > max_reprojection_px:
                        reason = (
                            f"instance {k}: point_2d disagrees with the pose and intrinsics by "
                            f"{inst['reprojection_px']:.1f} px"
                        )
                        problems.append({"file": f"{rel}@{offset}", "reason": reason})
                        continue
                    instances.append(
                        {
                            "file": rel,
                            "offset": int(offset),
                            "instance": k,
                            "category": category or inst["name"],
                            "R": inst["R"].tolist(),
                            "t": inst["t"].tolist(),
                            "s": inst["s"],
                            "K": frame["K"].tolist(),
                            "extents": inst["extents"].tolist(),
                        }
                    )
        except (RecordError, OSError) as err:
            problems.append({"file": rel, "reason": str(err).split(": ", 1)[-1]})
    return {"instances": instances, "problems": problems, "dropped": dict(dropped)}


class ObjectronDataset(Dataset):
    """Per-object Objectron samples (no ``points``); crops from the projected box keypoints.

    ``mask`` is the filled convex hull of the projected box (Objectron has no segmentation).
    Extra keys: ``extents (3,)`` (box size / s) and ``keypoints_2d (9, 2)``, the stored 2-D box
    keypoints (centre, then the 8 corners) in crop pixels.

    Args:
        root: a folder of record files (or one file); split: one of :data:`SPLITS`.
        image_size: square crop side; margin: relative margin around the keypoint box.
        categories: keep only these categories.
        occlusion: None or a block position of :func:`glissando.data.augment.occlude` (the
            occlusion study), blanked in the image and the box mask.
    """

    #: The dataset's categories in id order (``category_id`` k names entry k - 1).
    categories = OBJECTRON_CATEGORIES

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        *,
        image_size: int = 128,
        margin: float = 0.1,
        categories: list[str] | None = None,
        occlusion: str | None = None,
        strict: bool = False,
    ):
        if categories is not None:
            unknown = sorted(set(categories) - set(OBJECTRON_CATEGORIES))
            if unknown:
                raise UserError(
                    f"unknown Objectron categories {unknown}; known: "
                    f"{', '.join(OBJECTRON_CATEGORIES)}"
                )
        self.root = Path(root)
        self.split = split
        self.occlusion = check_occlusion(occlusion)
        index = index_objectron(root, split)
        if strict:
            raise_first_problem(self.root, index["problems"])
        self.records = [
            r for r in index["instances"] if categories is None or r["category"] in categories
        ]
        self.problems = index["problems"]
        self.image_size = int(image_size)
        self.margin = float(margin)

    def __len__(self) -> int:
        return len(self.records)

    def summary(self) -> dict[str, Any]:
        return {
            "split": self.split,
            "instances": len(self.records),
            "per_category": dict(Counter(r["category"] for r in self.records)),
            "problems": dict(Counter(p["reason"] for p in self.problems)),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch
        from PIL import Image, ImageDraw

        record = self.records[index]
        path = self.root / record["file"] if self.root.is_dir() else self.root
        try:
            data = read_record_at(path, record["offset"])
        except (RecordError, OSError) as err:
            raise SampleError(str(err)) from err
        frame = decode_frame(data, f"{path}@{record['offset']}")
        inst = frame["instances"][record["instance"]]
        kp = inst["keypoints_2d"]
        box = np.array(
            [kp[:, 0].min() - 0.5, kp[:, 1].min() - 0.5, kp[:, 0].max() + 0.5, kp[:, 1].max() + 0.5]
        )
        crop_box = geometry.square_box(box, self.margin)
        size = (self.image_size, self.image_size)
        image = crop_and_resize_u8(frame["image"], crop_box, size)
        K_crop = geometry.crop_intrinsics(frame["K"], crop_box, size)
        # Full-image pixels -> crop pixels: the affine map K_crop K^-1.
        uvw = np.concatenate([kp, np.ones((9, 1))], 1) @ (K_crop @ np.linalg.inv(frame["K"])).T
        keypoints_crop = uvw[:, :2] / uvw[:, 2:3]
        hull_px = keypoints_crop[1:]
        from scipy.spatial import ConvexHull, QhullError

        canvas = Image.new("L", size, 0)
        try:
            hull = hull_px[ConvexHull(hull_px).vertices]
            ImageDraw.Draw(canvas).polygon([tuple(p) for p in hull.tolist()], fill=1)
        except QhullError:
            pass
        mask = np.asarray(canvas, dtype=np.float32)
        if self.occlusion is not None:
            occlude(image, mask, self.occlusion)
        category = record["category"]
        return {
            "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
            "K_crop": torch.from_numpy(K_crop.astype(np.float32)),
            "R": torch.from_numpy(inst["R"].astype(np.float32)),
            "t": torch.from_numpy(inst["t"].astype(np.float32)),
            "s": torch.tensor(inst["s"], dtype=torch.float32),
            "extents": torch.from_numpy(inst["extents"].astype(np.float32)),
            "keypoints_2d": torch.from_numpy(keypoints_crop.astype(np.float32)),
            "category": category,
            "category_id": category_id(OBJECTRON_CATEGORIES, category),
            "instance_id": f"{record['file']}@{record['offset']}#{record['instance']}",
            "symmetric": category in OBJECTRON_SYMMETRIC,
            "handle_visible": True,
            "image_id": f"{record['file']}@{record['offset']}",
            "crop_box": torch.from_numpy(np.asarray(crop_box, np.float32)),
            "mask": torch.from_numpy(mask),
        }


def build_objectron_dataset(root: Path, split: str, options: DatasetOptions) -> ObjectronDataset:
    """The registry's Objectron builder (:mod:`glissando.data.registry`). Objectron has no
    shapes, no segmentation masks and no augmentation here: those options are refused."""
    no_shapes = "Objectron has no CAD shapes (no canonical points)"
    options.refuse(
        "objectron",
        # No training-only filters here: either value of training_filters is honoured.
        supported=("image_size", "categories", "occlusion", "training_filters"),
        why={
            "num_points": no_shapes + "; set data.num_points=null",
            "hierarchy": no_shapes,
            "mask_background": "Objectron has no object masks to blank the background with; "
            "set model.input_masked=false",
            "augment": "the Objectron loader has no augmentation; set data.augment=false",
            "cache_windows": "only the NOCS loader caches decoded windows; set "
            "data.cache_windows=false",
            "nocs_maps": "Objectron has no NOCS maps to train a dense head on; set "
            "model.nocs_head=false",
        },
    )
    split_record_files(root, split)
    return ObjectronDataset(
        root,
        split,
        image_size=options.square_side("objectron", 128),
        categories=None if options.categories is None else list(options.categories),
        occlusion=options.occlusion,
    )
