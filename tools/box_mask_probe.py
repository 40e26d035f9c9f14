"""Probe: what a user's box costs a model trained on masked crops, what a mask made from the box
wins back, and what a wrong focal length does to the metric pose.

Usage: python tools/box_mask_probe.py --model CKPT --data ROOT [--split camera_test]
       [--max-objects 150] [--user-margin 0.1] [--focal-scales 0.8 1.2]

For up to ``--max-objects`` objects of ``--split`` (evenly spaced over the split's objects, so
every category is in), the full frame goes through :class:`glissando.Predictor` as a user's photo
would, with the object's ground-truth category given:

- ``ground-truth mask``: the split's own instance mask (the evaluation's protocol);
- ``box, unmasked``: the ground-truth box grown by ``--user-margin`` of its width / height on
  every side (a box as a user draws it), ``box_mask="none"``;
- ``box + ellipse``: the ellipse inscribed in that box as the mask (the simplest mask a box gives);
- ``box + grabcut``: ``box_mask="grabcut"`` (glissando.predict_masks), the predictor's default;
- ``box + grabcut, predicted category``: the same without the category (the model's head names it;
  ``category_acc`` is how often it is right), i.e. ``glissando predict MODEL --image X --box ...``.

and, with the ground-truth mask, the intrinsics' focal lengths scaled by each ``--focal-scales``
factor (a user's guess off by that much). It prints one table per study: mask IoU against the
ground-truth mask, Chamfer x1000, 10deg10cm, rotation error, translation error, size error (the
metrics of glissando.evaluation.records, means over categories) and, for the focal study, the
median ratios of the predicted depth and size to those predicted with the true focal length.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from glissando.data.nocs import NOCSDataset
from glissando.evaluation.records import aggregate, object_metrics
from glissando.predict import Predictor
from glissando.predict_inputs import load_image
from glissando.predict_io import read_mask_file

COLUMNS = (
    ("chamfer_x1000", "Chamfer x1000", 1.0, 2),
    ("acc_10deg10cm", "10deg10cm %", 100.0, 1),
    ("rot_err_deg", "rot. err deg", 1.0, 1),
    ("trans_err_cm", "trans. err cm", 1.0, 1),
    ("scale_err_pct", "size err %", 1.0, 1),
)


def user_box(box: np.ndarray, margin: float, width: int, height: int) -> np.ndarray:
    """The tight pixel-edge ``box`` grown by ``margin`` of its width / height on every side,
    clipped to the image."""
    x0, y0, x1, y1 = box
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    return np.array(
        [
            max(x0 - dx, -0.5),
            max(y0 - dy, -0.5),
            min(x1 + dx, width - 0.5),
            min(y1 + dy, height - 0.5),
        ]
    )


def ellipse_mask(box: np.ndarray, width: int, height: int) -> np.ndarray:
    """The ellipse inscribed in the pixel-edge ``box``, as an ``(H, W)`` bool mask."""
    x0, y0, x1, y1 = box
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    cx, cy, rx, ry = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    return ((cols - cx) / rx) ** 2 + ((rows - cy) / ry) ** 2 <= 1.0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def record_of(sample: dict, prediction, points: np.ndarray) -> dict:
    """The fields :func:`glissando.evaluation.records.object_metrics` reads."""
    record = {
        "category": sample["category"],
        "category_id": int(sample["class_id"]),
        "symmetric": bool(sample["symmetric"]),
        "handle_visible": bool(sample["handle_visible"]),
        "R": np.asarray(sample["R"], np.float64),
        "t": np.asarray(sample["t"], np.float64),
        "s": float(sample["s"]),
        "points": points,
        "pred_points": prediction.points_canonical,
        "R_pred": prediction.R,
        "t_pred": prediction.t,
        "s_pred": prediction.s,
    }
    if prediction.category_source == "predicted":
        record["category_pred_id"] = prediction.category_id
    return record


def table(title: str, rows: dict, categories, extra: dict | None = None) -> str:
    """A markdown table: one row per method, means over categories."""
    extra = extra or {}
    names = [name for name, *_ in COLUMNS]
    header = ["method", *extra, *(label for _, label, _, _ in COLUMNS), "category acc %"]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for method, records in rows.items():
        object_metrics(records)
        overall = aggregate(records, categories)["overall"]
        cells = [method, *(extra[column].get(method, "-") for column in extra)]
        for name, (_, _, factor, digits) in zip(names, COLUMNS):
            cells.append(f"{overall[name] * factor:.{digits}f}")
        accuracy = overall.get("category_acc")
        cells.append("-" if accuracy is None else f"{100 * accuracy:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="weights folder or training checkpoint")
    parser.add_argument("--data", required=True, type=Path, help="NOCS-format dataset root")
    parser.add_argument("--split", default="camera_test")
    parser.add_argument("--max-objects", type=int, default=150)
    parser.add_argument("--user-margin", type=float, default=0.1)
    parser.add_argument("--focal-scales", type=float, nargs="*", default=[0.8, 1.2])
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    predictor = Predictor.from_pretrained(args.model)
    dataset = NOCSDataset(
        args.data, args.split, n_points=predictor.config.num_points, progress=False
    )
    records = dataset.records
    picked = np.unique(np.linspace(0, len(records) - 1, min(args.max_objects, len(records))))
    categories = predictor.categories or list(NOCSDataset.categories)
    methods = (
        "ground-truth mask",
        "box, unmasked",
        "box + ellipse",
        "box + grabcut",
        "box + grabcut, predicted category",
    )
    rows: dict[str, list] = {m: [] for m in methods}
    ious: dict[str, list] = {m: [] for m in ("box, unmasked", "box + ellipse", "box + grabcut")}
    focal_rows: dict[str, list] = {f"focal x{f:g}": [] for f in (1.0, *args.focal_scales)}
    depth_ratios: dict[str, list] = {name: [] for name in focal_rows}
    size_ratios: dict[str, list] = {name: [] for name in focal_rows}
    grabcut_seconds = 0.0
    start = time.perf_counter()
    for index in picked.astype(int):
        sample = records[index]
        base = args.data / sample["image"]
        image = f"{base}_color.png"
        pixels = load_image(image)
        height, width = pixels.shape[:2]
        truth = read_mask_file(f"{base}_mask.png") == sample["instance_id"]
        if not truth.any():
            continue
        K = np.asarray(sample["K"], np.float64)
        box = user_box(np.asarray(sample["box"], np.float64), args.user_margin, width, height)
        points = dataset.points_of(sample)
        category = [sample["category"]]

        def run(categories=category, intrinsics=K, image=pixels, **objects):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the box-crop warning, once per object
                return predictor.predict(image, intrinsics, categories=categories, **objects)[0]

        with_truth = run(masks=[truth])
        rows["ground-truth mask"].append(record_of(sample, with_truth, points))
        unmasked = run(boxes=[box], box_mask="none")
        rows["box, unmasked"].append(record_of(sample, unmasked, points))
        filled = np.zeros_like(truth)
        c0, r0 = int(np.ceil(box[0])), int(np.ceil(box[1]))
        filled[r0 : int(np.floor(box[3])) + 1, c0 : int(np.floor(box[2])) + 1] = True
        ious["box, unmasked"].append(iou(filled, truth))
        ellipse = ellipse_mask(box, width, height)
        ious["box + ellipse"].append(iou(ellipse, truth))
        rows["box + ellipse"].append(record_of(sample, run(masks=[ellipse]), points))
        tick = time.perf_counter()
        grabcut = run(boxes=[box])
        grabcut_seconds += time.perf_counter() - tick
        mask = grabcut.mask if grabcut.mask is not None else np.zeros_like(truth)
        ious["box + grabcut"].append(iou(mask, truth))
        rows["box + grabcut"].append(record_of(sample, grabcut, points))
        # The same crop as from the box (a mask's box sets it), without running GrabCut again.
        objects = dict(boxes=[box]) if grabcut.mask is None else dict(masks=[grabcut.mask])
        predicted = run(categories=None, **objects)
        rows["box + grabcut, predicted category"].append(record_of(sample, predicted, points))
        for scale in (1.0, *args.focal_scales):
            scaled = K.copy()
            scaled[0, 0] *= scale
            scaled[1, 1] *= scale
            name = f"focal x{scale:g}"
            off = run(intrinsics=scaled, masks=[truth])
            focal_rows[name].append(record_of(sample, off, points))
            depth_ratios[name].append(float(off.t[2] / with_truth.t[2]))
            size_ratios[name].append(float(off.s / with_truth.s))
    count = len(rows["ground-truth mask"])
    print(
        f"{count} objects of {args.split} ({args.data}); user boxes: ground-truth box + "
        f"{args.user_margin:g} of its side on each side; {time.perf_counter() - start:.0f} s, "
        f"GrabCut + network {1000 * grabcut_seconds / max(count, 1):.0f} ms per object\n"
    )
    ious["box + grabcut, predicted category"] = ious["box + grabcut"]
    mask_iou = {"mask IoU": {m: f"{np.mean(v):.3f}" for m, v in ious.items() if v}}
    mask_iou["mask IoU"]["ground-truth mask"] = "1"
    print(table("Masks from boxes", rows, categories, mask_iou))
    print()
    ratios = {
        "depth / depth at true f": {m: f"{np.median(v):.3f}" for m, v in depth_ratios.items()},
        "size / size at true f": {m: f"{np.median(v):.3f}" for m, v in size_ratios.items()},
    }
    print(table("Focal length off (ground-truth masks)", focal_rows, categories, ratios))


if __name__ == "__main__":
    main()
