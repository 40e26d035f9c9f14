"""Inference on full images: crops from masks or boxes, Glissando-Net in batches, posed clouds.

>>> predictor = Predictor.from_pretrained("weights/")            # doctest: +SKIP
>>> objects = predictor.predict("img.png", K, boxes=[[100, 80, 260, 240]])  # doctest: +SKIP
>>> objects[0].R, objects[0].t, objects[0].s, objects[0].points_camera  # doctest: +SKIP

Conventions (``docs/internals.md``, ``docs/inference.md``): OpenCV camera frame in metres; pixel
centres at integer coordinates; boxes ``(x0, y0, x1, y1)`` in *pixel-edge* coordinates (the whole
``W x H`` image is ``(-0.5, -0.5, W - 0.5, H - 0.5)``); the pose maps canonical (NOCS) points to
the camera, ``x_cam = s * R @ x_can + t``; quaternions are ``xyzw``.

Each object is cropped as in training (:class:`glissando.data.nocs.NOCSDataset`): the mask's (or
box's) bounding box is enlarged by ``crop_margin`` into a square (or into the aspect of the
model's ``image_size``), resampled bilinearly to ``image_size`` with zeros outside the image, and
given its own intrinsics ``K_crop`` (:func:`glissando.geometry.crop_intrinsics`). The inputs'
checks and the crops are in :mod:`glissando.predict_inputs`; the file formats of the CLI in
:mod:`glissando.predict_io`.

Two things a photo often lacks are made here from what the model has: the mask of an object given
by a box, for a model trained on masked crops (``config.input_masked``: GrabCut inside the box,
:mod:`glissando.predict_masks`), and the category of an object given without one, for a model
with the auxiliary category head (``config.num_categories > 0``: the head's most probable class).
Each object's result says where its mask and category came from (``mask_source``,
``category_source``).
"""

from __future__ import annotations

import dataclasses
import logging
import numbers
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando.devices import resolve_device
from glissando.errors import UserError
from glissando.predict_inputs import (
    check_intrinsics,
    collect_masks,
    crop_object,
    load_image,
    model_crop_box,
)
from glissando.predict_io import check_boxes
from glissando.predict_masks import DEFAULT_BOX_MASK, box_mask, check_box_mask_method

log = logging.getLogger(__name__)

#: Relative crop margin around the object's box; the NOCS training loader's default.
DEFAULT_CROP_MARGIN = 0.1
#: Margins accepted: -0.5 cuts the crop to half the object box; 3 makes the object a quarter
#: of the crop's width. Beyond either the network sees an input unlike any it was trained on.
CROP_MARGIN_RANGE = (-0.5, 3.0)
BACKENDS = ("torch", "onnxruntime")
#: The category head's logits among the runners' outputs, ``(B, num_categories)``.
CATEGORY_LOGITS = "category_logits"

__all__ = ["Predictor", "ObjectPrediction", "load_image", "check_intrinsics", "DEFAULT_CROP_MARGIN"]


# ------------------------------------------------------------------------------------------------
# results


@dataclasses.dataclass
class ObjectPrediction:
    """One object's prediction (numpy arrays, float32 unless noted).

    Attributes:
        index: position of the object in the input lists (masks / boxes).
        points_canonical: (N, 3) canonical cloud (NOCS frame, ~[-0.5, 0.5]^3).
        R: (3, 3) rotation canonical -> camera.
        quaternion: (4,) the same rotation, unit, ``xyzw``.
        t: (3,) object centre in the camera frame, metres.
        s: metric tight-bbox diagonal, metres.
        points_camera: (N, 3) ``s * R @ x + t`` for every canonical point, metres.
        crop_box: (4,) float64 ``(x0, y0, x1, y1)`` of the crop in full-image pixel-edge
            coordinates (may extend past the image; zeros were sampled there).
        object_box: (4,) float64 the object's box before the margin (from the mask or as given).
        K_crop: (3, 3) float64 intrinsics of the crop.
        crop: (h, w, 3) float32 RGB crop in [0, 1] that the network saw (``image_size``).
        category: category name if known (given, looked up from ``category_id``, or predicted),
            else None.
        category_id: 1-based category id if known, else None.
        score: detection score if given, else None.
        category_source: ``"given"`` (by the caller), ``"predicted"`` (the model's category head,
            for an object given without one) or None (no category).
        category_probability: the head's probability of the predicted category (in (0, 1]) when
            ``category_source`` is ``"predicted"``, else None.
        mask_source: ``"given"`` (a mask was passed), ``"grabcut"`` (made from the box for a model
            trained on masked crops, :mod:`glissando.predict_masks`) or ``"none"`` (the crop keeps
            the background: a box for a model trained on unmasked crops, ``box_mask="none"``, or
            a box where GrabCut found no object).
        mask: (H, W) bool mask of the object in the full image when ``mask_source`` is
            ``"given"`` or ``"grabcut"``, else None.
    """

    index: int
    points_canonical: np.ndarray
    R: np.ndarray
    quaternion: np.ndarray
    t: np.ndarray
    s: float
    points_camera: np.ndarray
    crop_box: np.ndarray
    object_box: np.ndarray
    K_crop: np.ndarray
    crop: np.ndarray
    category: str | None = None
    category_id: int | None = None
    score: float | None = None
    category_source: str | None = None
    category_probability: float | None = None
    mask_source: str = "none"
    mask: np.ndarray | None = dataclasses.field(default=None, repr=False)

    def pose_dict(self) -> dict[str, Any]:
        """JSON-ready pose (the content of the CLI's ``pose.json``)."""
        return {
            "index": self.index,
            "category": self.category,
            "category_id": self.category_id,
            "category_source": self.category_source,
            "category_probability": self.category_probability,
            "score": self.score,
            "mask_source": self.mask_source,
            "R": np.asarray(self.R, dtype=np.float64).tolist(),
            "quaternion": np.asarray(self.quaternion, dtype=np.float64).tolist(),
            "quaternion_order": "xyzw",
            "t": np.asarray(self.t, dtype=np.float64).tolist(),
            "t_units": "m",
            "s": float(self.s),
            "s_meaning": "metric diagonal of the object's tight bounding box, m",
            "convention": "x_cam = s * R @ x_can + t; OpenCV camera frame (x right, y down, "
            "z forward); canonical frame NOCS (bbox centred, diagonal 1, symmetry axis +y)",
            "crop_box_xyxy": np.asarray(self.crop_box, dtype=np.float64).tolist(),
            "object_box_xyxy": np.asarray(self.object_box, dtype=np.float64).tolist(),
            "box_convention": "pixel edges; pixel centres at integers; image = "
            "(-0.5, -0.5, W-0.5, H-0.5)",
            "K_crop": np.asarray(self.K_crop, dtype=np.float64).tolist(),
            "num_points": int(len(self.points_canonical)),
        }


# ------------------------------------------------------------------------------------------------
# backends


class _TorchRunner:
    def __init__(self, model, device: str):
        import torch

        self.torch = torch
        self.device = resolve_device(device, "device")
        self.model = model.to(self.device).eval()

    def __call__(
        self, images: np.ndarray, K_crop: np.ndarray, category_id: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        torch = self.torch
        ids = None if category_id is None else torch.from_numpy(category_id).to(self.device)
        with torch.inference_mode():
            out = self.model(
                torch.from_numpy(images).to(self.device),
                torch.from_numpy(K_crop).to(self.device),
                category_id=ids,
            )
        arrays = {
            "points": out.points.float().cpu().numpy(),
            "quaternion": out.quaternion.float().cpu().numpy(),
            "rotation": out.rotation.float().cpu().numpy(),
            "translation": out.translation.float().cpu().numpy(),
            "scale": out.scale.float().cpu().numpy(),
        }
        if out.category_logits is not None:
            arrays[CATEGORY_LOGITS] = out.category_logits.float().cpu().numpy()
        return arrays

    @property
    def has_category_logits(self) -> bool:
        return self.model.category_head is not None


class _OnnxRunner:
    def __init__(self, session):
        self.session = session
        self.output_names = [output.name for output in session.get_outputs()]

    @property
    def has_category_logits(self) -> bool:
        from glissando.export import CATEGORY_LOGITS_OUTPUT

        return CATEGORY_LOGITS_OUTPUT in self.output_names

    def __call__(
        self, images: np.ndarray, K_crop: np.ndarray, category_id: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        import torch

        from glissando.export import CATEGORY_INPUT, CATEGORY_LOGITS_OUTPUT
        from glissando.geometry import quaternion_to_matrix

        feeds = {"image": images, "K_crop": K_crop}
        if category_id is not None:
            feeds[CATEGORY_INPUT] = category_id
        out = dict(zip(self.output_names, self.session.run(None, feeds)))
        rotation = quaternion_to_matrix(torch.from_numpy(out["quaternion"])).numpy()
        arrays = {
            "points": out["points"],
            "quaternion": out["quaternion"],
            "rotation": rotation.astype(np.float32),
            "translation": out["translation"],
            "scale": out["scale"],
        }
        if CATEGORY_LOGITS_OUTPUT in out:
            arrays[CATEGORY_LOGITS] = out[CATEGORY_LOGITS_OUTPUT]
        return arrays


# ------------------------------------------------------------------------------------------------
# predictor


class Predictor:
    """Category-level pose, size and shape for objects in full images.

    Args:
        model: a ``GlissandoNet`` (None only with ``session``).
        meta: the weights ``config.json`` content (categories, ...); default built from the model.
        backend: ``"torch"`` (eager PyTorch) or ``"onnxruntime"`` (the model is exported to ONNX in
            memory unless ``session`` is given).
        device: torch device for the torch backend (``"cpu"``, ``"cuda"``, ...).
        batch_size: crops per network call.
        crop_margin: relative margin of the crop around each object's box (training's value).
        session: an ``onnxruntime.InferenceSession`` of an exported model (backend onnxruntime).
        config: the ``GlissandoConfig`` when ``model`` is None.
        threads: onnxruntime intra-op threads (default: onnxruntime's choice).

    Use :meth:`from_pretrained` to load a weights folder, a training checkpoint or an ``.onnx``.
    """

    def __init__(
        self,
        model=None,
        meta: dict | None = None,
        *,
        backend: str = "torch",
        device: str = "cpu",
        batch_size: int = 16,
        crop_margin: float = DEFAULT_CROP_MARGIN,
        session=None,
        config=None,
        threads: int | None = None,
    ):
        from glissando.weights import weights_config

        if backend not in BACKENDS:
            raise UserError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if not (isinstance(batch_size, int) and batch_size > 0):
            raise UserError(f"batch_size: expected a positive integer, got {batch_size!r}")
        lo, hi = CROP_MARGIN_RANGE
        real = isinstance(crop_margin, numbers.Real) and not isinstance(crop_margin, bool)
        if not (real and lo <= crop_margin <= hi):
            raise UserError(
                f"crop_margin: expected a relative margin in [{lo:g}, {hi:g}] (training used "
                f"{DEFAULT_CROP_MARGIN:g}: a crop 10% wider than the object's box), "
                f"got {crop_margin!r}"
            )
        if model is None and session is None:
            raise UserError("Predictor: pass a model, or an onnxruntime session with its config")
        if model is not None:
            config = model.config
        if config is None:
            raise UserError("Predictor: config is required with a bare ONNX session")
        self.config = config
        self.meta = meta if meta is not None else weights_config(config, [])
        self.categories: list[str] = list(self.meta.get("categories") or [])
        self.backend = backend
        self.batch_size = batch_size
        self.crop_margin = float(crop_margin)
        self.model = model
        if backend == "torch":
            if model is None:
                raise UserError("backend 'torch' needs a model (got only an ONNX session)")
            self._run = _TorchRunner(model, device)
        else:
            from glissando.export import export_onnx, onnx_session

            if session is None:
                session = onnx_session(export_onnx(model, meta=self.meta), threads=threads)
            self._run = _OnnxRunner(session)

    @property
    def predicts_category(self) -> bool:
        """True when the model's category head (``config.num_categories > 0``) is available
        through this backend, so that objects given without a category get the predicted one
        (an ONNX graph exported before the head's output was added lacks it)."""
        return self.config.num_categories > 0 and self._run.has_category_logits

    @classmethod
    def from_pretrained(cls, path: str | Path, **kwargs) -> Predictor:
        """Load a weights folder (``model.safetensors`` + ``config.json``), a training checkpoint
        (``.ckpt``, read with ``weights_only=True``) or an exported ``.onnx`` (implies
        ``backend="onnxruntime"``). Keyword arguments go to :class:`Predictor`."""
        path = Path(path)
        if path.suffix == ".onnx":
            from glissando.export import onnx_session, read_onnx_config

            if kwargs.get("backend", "onnxruntime") != "onnxruntime":
                raise UserError(f"{path}: an ONNX file runs only with backend='onnxruntime'")
            kwargs["backend"] = "onnxruntime"
            session = onnx_session(path, threads=kwargs.pop("threads", None))
            config, meta = read_onnx_config(session, str(path))
            return cls(None, meta, session=session, config=config, **kwargs)
        from glissando.weights import load_model

        model, meta = load_model(path)
        return cls(model, meta, **kwargs)

    # --------------------------------------------------------------------------------------------
    def run_crops(
        self, crops: np.ndarray, K_crop: np.ndarray, category_id: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Run the network on prepared crops, in batches of ``batch_size``.

        Args:
            crops: (B, 3, H, W) float32 in [0, 1], ``(H, W) = config.image_size``.
            K_crop: (B, 3, 3) crop intrinsics.
            category_id: (B,) 1-based category ids; required by (and only used by) a model that
                takes the category as input (``config.category_input``).

        Returns:
            dict of numpy float32 arrays ``points (B, N, 3)``, ``quaternion (B, 4)`` xyzw,
            ``rotation (B, 3, 3)``, ``translation (B, 3)`` m, ``scale (B,)`` m, and
            ``category_logits (B, num_categories)`` where :attr:`predicts_category`.
        """
        crops = np.ascontiguousarray(crops, dtype=np.float32)
        K_crop = np.ascontiguousarray(K_crop, dtype=np.float32)
        height, width = self.config.image_size
        if crops.ndim != 4 or crops.shape[1:] != (3, height, width):
            raise UserError(f"crops: expected (B, 3, {height}, {width}), got {crops.shape}")
        if K_crop.shape != (len(crops), 3, 3):
            raise UserError(f"K_crop: expected ({len(crops)}, 3, 3), got {K_crop.shape}")
        ids = None
        if self.config.category_input:
            if category_id is None:
                raise UserError(
                    "category_id: this model takes each object's category as input "
                    "(config category_input); pass one 1-based id per crop"
                )
            ids = np.asarray(category_id).astype(np.int64).reshape(-1)
            count = self.config.num_categories
            if ids.shape != (len(crops),) or ((ids < 1) | (ids > count)).any():
                raise UserError(
                    f"category_id: expected {len(crops)} ids in 1..{count}, got {ids.tolist()}"
                )
        parts = [
            self._run(
                crops[i : i + self.batch_size],
                K_crop[i : i + self.batch_size],
                None if ids is None else ids[i : i + self.batch_size],
            )
            for i in range(0, len(crops), self.batch_size)
        ]
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def _category(self, value, index: int) -> tuple[str | None, int | None]:
        if value is None:
            return None, None
        if isinstance(value, bool):
            raise UserError(f"categories[{index}]: expected a name or a 1-based id, got {value!r}")
        if isinstance(value, int | np.integer):
            category_id = int(value)
            name = (
                self.categories[category_id - 1]
                if 1 <= category_id <= len(self.categories)
                else None
            )
            return name, category_id
        if isinstance(value, str):
            category_id = self.categories.index(value) + 1 if value in self.categories else None
            return value, category_id
        raise UserError(f"categories[{index}]: expected a name or a 1-based id, got {value!r}")

    def predict(
        self,
        image,
        K,
        masks=None,
        boxes=None,
        categories: Sequence | None = None,
        scores: Sequence[float] | None = None,
        box_mask: str = DEFAULT_BOX_MASK,
    ) -> list[ObjectPrediction]:
        """Predict pose, size and canonical shape of every object given by a mask or a box.

        Args:
            image: the full image (see :func:`load_image`: path, PIL, numpy, torch).
            K: its intrinsics, (3, 3) or (fx, fy, cx, cy) in pixels (pixel centres at integers);
                for a photo without calibration see :func:`glissando.predict_camera.
                photo_intrinsics`.
            masks: one (H, W) mask, an (M, H, W) stack, or a list of masks / mask files (nonzero =
                object); each must match the image size and be non-empty. For a model trained
                on masked crops (``config.input_masked``) the pixels outside the mask are set to
                0, as in training.
            boxes: (4,) or (M, 4) ``(x0, y0, x1, y1)`` pixel-edge boxes inside the image (half a
                pixel of overhang is clipped). Give masks or boxes, not both; with neither, the
                whole image is one object (for images that already are object crops).
            categories: per object, a category name, a 1-based id into the model's category list,
                or None; echoed in the results. The paper's Glissando-Net takes no category; a
                model with ``config.category_input`` needs one per object, and an object without
                one gets the category head's prediction (``category_source="predicted"``) where
                the model has the head (:attr:`predicts_category`).
            scores: per object detection scores, echoed.
            box_mask: how a model trained on masked crops gets masks for ``boxes``: ``"grabcut"``
                (GrabCut inside each box, :mod:`glissando.predict_masks`; the crop is then made
                around the mask's box, as in training) or ``"none"`` (the crop keeps the
                background, with a warning). Models trained on unmasked crops never mask.

        Returns:
            One :class:`ObjectPrediction` per object, in input order.
        """
        box_mask = check_box_mask_method(box_mask)
        pixels = load_image(image)
        height, width = pixels.shape[:2]
        K = check_intrinsics(K)
        if masks is not None and boxes is not None:
            raise UserError("predict: pass masks or boxes, not both")
        from glissando import geometry

        object_masks: list[np.ndarray | None]
        if masks is not None:
            object_masks = list(collect_masks(masks, (height, width)))
            mask_sources = ["given"] * len(object_masks)
            object_boxes = [geometry.mask_box(m) for m in object_masks]
        elif boxes is not None:
            object_boxes = check_boxes(boxes, (height, width))
            object_masks, mask_sources = self._box_masks(pixels, object_boxes, box_mask)
            # A mask made from a box sets the crop as a given mask does (its tight box + margin):
            # the object then fills the crop as in training, however loose the box was drawn.
            object_boxes = [
                b if m is None else geometry.mask_box(m) for b, m in zip(object_boxes, object_masks)
            ]
        else:
            object_boxes = [np.array([-0.5, -0.5, width - 0.5, height - 0.5])]
            object_masks, mask_sources = [None], ["none"]
        count = len(object_boxes)
        if count == 0:
            return []
        for name, values in (("categories", categories), ("scores", scores)):
            if values is not None and len(values) != count:
                raise UserError(f"{name}: {len(values)} entries for {count} objects")

        out_h, out_w = self.config.image_size
        crop_boxes = [model_crop_box(b, self.crop_margin, (out_h, out_w)) for b in object_boxes]
        crops = np.stack([crop_object(pixels, b, (out_w, out_h)) for b in crop_boxes])
        if self.config.input_masked:
            # The model was trained on crops with a black background (the paper's input).
            from glissando.data.crops import crop_and_resize_mask

            for crop, mask, box in zip(crops, object_masks, crop_boxes):
                if mask is not None:
                    crop *= crop_and_resize_mask(mask, box, (out_w, out_h))[:, :, None]
        K_crops = np.stack([geometry.crop_intrinsics(K, b, (out_w, out_h)) for b in crop_boxes])
        given = [categories[i] if categories else None for i in range(count)]
        named = [self._category(value, i) for i, value in enumerate(given)]
        unnamed = [i for i, value in enumerate(given) if value is None]
        probabilities: dict[int, float] = {}
        images = crops.transpose(0, 3, 1, 2)
        category_ids = None
        if self.config.category_input:
            if unnamed and self.predicts_category:
                # The head reads only the image, so any id serves for this first pass; the second
                # pass below then runs with the predicted ids.
                first = self.run_crops(
                    images[unnamed], K_crops[unnamed], np.ones(len(unnamed), np.int64)
                )
                self._name_predicted(first[CATEGORY_LOGITS], unnamed, named, probabilities)
            for i, (name, category_id) in enumerate(named):
                if category_id is None:
                    raise UserError(
                        f"categories[{i}]: this model takes each object's category as input "
                        f"(config category_input){self._no_head_reason()}; give one of "
                        f"{self.categories} or its 1-based id, got {name!r}"
                    )
            category_ids = np.array([category_id for _, category_id in named], np.int64)
        outputs = self.run_crops(images, K_crops, category_ids)
        if unnamed and not self.config.category_input and CATEGORY_LOGITS in outputs:
            self._name_predicted(outputs[CATEGORY_LOGITS][unnamed], unnamed, named, probabilities)

        results = []
        for i in range(count):
            R, t, s = outputs["rotation"][i], outputs["translation"][i], float(outputs["scale"][i])
            points = outputs["points"][i]
            name, category_id = named[i]
            if i in probabilities:
                source = "predicted"
            else:
                source = "given" if given[i] is not None else None
            results.append(
                ObjectPrediction(
                    index=i,
                    points_canonical=points,
                    R=R,
                    quaternion=outputs["quaternion"][i],
                    t=t,
                    s=s,
                    points_camera=(s * points @ R.T + t).astype(np.float32),
                    crop_box=crop_boxes[i],
                    object_box=np.asarray(object_boxes[i], dtype=np.float64),
                    K_crop=K_crops[i],
                    crop=crops[i],
                    category=name,
                    category_id=category_id,
                    score=None if scores is None or scores[i] is None else float(scores[i]),
                    category_source=source,
                    category_probability=probabilities.get(i),
                    mask_source=mask_sources[i],
                    mask=object_masks[i],
                )
            )
        return results

    def _box_masks(
        self, pixels: np.ndarray, boxes: list[np.ndarray], method: str
    ) -> tuple[list[np.ndarray | None], list[str]]:
        """Per box, the mask the crop gets (None: unmasked) and its ``mask_source``."""
        if not self.config.input_masked:
            return [None] * len(boxes), ["none"] * len(boxes)
        if method == "none":
            warnings.warn(
                "predict: this model was trained on masked crops (config input_masked) and "
                "box_mask is 'none': the background stays in the crop and accuracy drops "
                "(docs/results.md, Masks from boxes)",
                stacklevel=3,
            )
            return [None] * len(boxes), ["none"] * len(boxes)
        masks: list[np.ndarray | None] = []
        for i, box in enumerate(boxes):
            mask = box_mask(pixels, box, method)
            if mask is None:
                warnings.warn(
                    f"boxes[{i}]: {method} found no object in the box; its crop keeps the "
                    "background (pass a mask)",
                    stacklevel=3,
                )
            masks.append(mask)
        return masks, [method if m is not None else "none" for m in masks]

    def _name_predicted(self, logits, indices, named, probabilities) -> None:
        """Fill ``named[i]`` (name, id) and ``probabilities[i]`` for the objects ``indices`` from
        the head's ``logits (len(indices), C)``: the most probable class and its probability."""
        logits = np.asarray(logits, dtype=np.float64)
        shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
        softmax = shifted / shifted.sum(axis=1, keepdims=True)
        for row, i in enumerate(indices):
            k = int(softmax[row].argmax())
            name = self.categories[k] if k < len(self.categories) else None
            named[i] = (name, k + 1)
            probabilities[i] = float(softmax[row, k])

    def _no_head_reason(self) -> str:
        if self.config.num_categories > 0 and not self.predicts_category:
            return " and its ONNX graph has no category_logits output (re-export it)"
        return ""
