"""The evaluation's matplotlib figures (PNG, Agg backend), drawn from the per-object records.

- :func:`qualitative_grid`: input crop | ground-truth shape with ground-truth rotation | predicted
  shape with predicted rotation (the paper's qualitative figures), one object per row;
- :func:`overlay_grid`: the predicted posed cloud (with its box and axes) projected on the crop;
- :func:`training_curves`: loss terms and validation metrics against the optimizer step, from a
  run's ``metrics.csv``;
- :func:`write_figures`: the three of them as ``figures/{qualitative,overlays,curves}.png`` of an
  evaluation folder, from the records of :mod:`glissando.evaluation.records`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _matplotlib():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save_figure(plt, fig, path: str | Path) -> Path:
    """Lay out ``fig``, write it as a PNG to ``path`` (creating folders), close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _upscale(image: np.ndarray, K: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour upscaling of ``(H, W, 3) uint8`` by an integer factor, with its K.

    Pixel centres stay at integers: ``u' = factor * (u + 0.5) - 0.5``.
    """
    big = np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)
    scale = np.diag([float(factor), float(factor), 1.0])
    K_big = scale @ np.asarray(K, dtype=np.float64)
    K_big[0, 2] += 0.5 * (factor - 1)
    K_big[1, 2] += 0.5 * (factor - 1)
    return big, K_big


def to_uint8_image(image_chw: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` float in [0, 1] -> ``(H, W, 3) uint8``."""
    image = np.asarray(image_chw, dtype=np.float32)
    return (np.clip(image.transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)


def _camera_view(ax) -> None:
    # Clouds rotated into the camera frame (x right, y down, z forward): look along +z with y down.
    ax.view_init(elev=-90, azim=-90)
    ax.set_axis_off()


def qualitative_grid(items: Sequence[Mapping[str, Any]], path: str | Path, title: str = "") -> Path:
    """The paper's qualitative figure: one row per object.

    Each item: ``image (3,H,W)`` float, ``gt_points (N,3)``, ``R_gt (3,3)``, ``pred_points (M,3)``,
    ``R_pred (3,3)``, and optional ``label`` (str). Clouds are shown rotated into the camera frame,
    viewed along the optical axis, coloured by canonical coordinates (NOCS colours).
    """
    from glissando import viz

    plt = _matplotlib()
    rows = max(1, len(items))
    fig = plt.figure(figsize=(7.5, 2.5 * rows))
    for i, item in enumerate(items):
        ax = fig.add_subplot(rows, 3, 3 * i + 1)
        ax.imshow(to_uint8_image(item["image"]))
        ax.set_axis_off()
        ax.set_title(item.get("label", ""), fontsize=8)
        for column, (points, R, name) in enumerate(
            [
                (item["gt_points"], item["R_gt"], "ground truth"),
                (item["pred_points"], item["R_pred"], "prediction"),
            ]
        ):
            ax3 = fig.add_subplot(rows, 3, 3 * i + 2 + column, projection="3d")
            viz.plot_points(ax3, np.asarray(points), R=np.asarray(R), size=1.5)
            _camera_view(ax3)
            if i == 0:
                ax3.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save_figure(plt, fig, path)


def overlay_grid(
    items: Sequence[Mapping[str, Any]], path: str | Path, columns: int = 4, upscale: int = 3
) -> Path:
    """Predicted posed clouds projected on their input crops (:func:`glissando.viz.draw_overlay`).

    Each item: ``image (3,H,W)`` float, ``K_crop (3,3)``, ``R``, ``t`` (m), ``s`` (m),
    ``points (N,3)`` canonical prediction, optional ``label``.
    """
    from glissando import viz

    plt = _matplotlib()
    n = max(1, len(items))
    columns = min(columns, n)
    rows = math.ceil(n / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(2.6 * columns, 2.8 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, item in zip(axes.ravel(), items):
        image, K = _upscale(to_uint8_image(item["image"]), np.asarray(item["K_crop"]), upscale)
        points = np.asarray(item["points"], dtype=np.float64)
        extents = points.max(axis=0) - points.min(axis=0) if len(points) else None
        drawn = viz.draw_overlay(
            image,
            K,
            np.asarray(item["R"]),
            np.asarray(item["t"]),
            float(item["s"]),
            points,
            extents,
        )
        ax.imshow(drawn)
        ax.set_title(item.get("label", ""), fontsize=8)
    return _save_figure(plt, fig, path)


#: Curves drawn by :func:`training_curves`: (panel title, metric names, log y axis).
CURVE_PANELS = (
    ("training loss (weighted total)", ("train/loss",), True),
    ("loss terms (unweighted)", ("train/shape", "train/kld", "train/pose", "train/scale"), True),
    ("validation Chamfer x1000", ("val/chamfer_x1000",), False),
    ("validation pose", ("val/acc_10deg10cm", "val/rot_err_deg", "val/trans_err_cm"), False),
)


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(values) < window:
        return values
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window - 1, values[0]), values])
    return np.convolve(padded, kernel, mode="valid")


def training_curves(metrics_csv: str | Path, path: str | Path) -> Path:
    """Loss and validation curves against the optimizer step from ``RUN/metrics.csv``."""
    from glissando.train.callbacks import read_metrics_csv

    plt = _matplotlib()
    curves = read_metrics_csv(metrics_csv)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
    for ax, (title, names, log) in zip(axes.ravel(), CURVE_PANELS):
        drawn = False
        for name in names:
            points = curves.get(name)
            if not points:
                continue
            steps = np.array([p[0] for p in points], dtype=float)
            values = np.array([p[1] for p in points], dtype=float)
            if name.startswith("train/") and len(values) > 20:
                ax.plot(steps, values, alpha=0.25, linewidth=0.8)
                ax.plot(
                    steps,
                    _smooth(values, 10),
                    label=name.split("/", 1)[1],
                    linewidth=1.3,
                    color=ax.lines[-1].get_color(),
                )
            else:
                label = name.split("/", 1)[1]
                if name == "val/acc_10deg10cm":
                    values = 100 * values
                    label += " (%)"
                ax.plot(steps, values, marker="o", markersize=3, label=label)
            drawn = True
        if log and drawn and all(v > 0 for n in names for _, v in curves.get(n, [])):
            ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("optimizer step")
        if drawn:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
        ax.grid(alpha=0.3)
    return _save_figure(plt, fig, path)


def figure_records(records: Sequence[Mapping[str, Any]], count: int) -> list[Mapping[str, Any]]:
    """Up to ``count`` records with images, one per category first, then in order."""
    with_image = [i for i, r in enumerate(records) if "image" in r]
    chosen, seen = [], set()
    for i in with_image:
        if records[i]["category"] not in seen:
            chosen.append(i)
            seen.add(records[i]["category"])
    for i in with_image:
        if len(chosen) >= count:
            break
        if i not in chosen:
            chosen.append(i)
    return [records[i] for i in chosen[:count]]


def write_figures(records, out_dir: Path, checkpoint, metrics_csv) -> dict[str, str]:
    """``figures/{qualitative,overlays,curves}.png`` (what the records allow); returns the
    paths written, relative to ``out_dir``."""
    figure_paths: dict[str, str] = {}
    items = figure_records(records, 6)
    if items and all("points" in r for r in items):
        qualitative_grid(
            [
                {
                    "image": r["image"],
                    "gt_points": r["points"],
                    "R_gt": r["R"],
                    "pred_points": r["pred_points"],
                    "R_pred": r["R_pred"],
                    "label": f"{r['category']} ({r['chamfer_x1000']:.2f}, "
                    f"{r['rot_err_deg']:.0f} deg)",
                }
                for r in items
            ],
            out_dir / "figures" / "qualitative.png",
        )
        figure_paths["qualitative"] = "figures/qualitative.png"
    overlay_items = figure_records(records, 8)
    if overlay_items:
        overlay_grid(
            [
                {
                    "image": r["image"],
                    "K_crop": r["K_crop"],
                    "R": r["R_pred"],
                    "t": r["t_pred"],
                    "s": r["s_pred"],
                    "points": r["pred_points"],
                    "label": f"{r['category']}: {r['rot_err_deg']:.0f} deg, "
                    f"{r['trans_err_cm']:.1f} cm",
                }
                for r in overlay_items
            ],
            out_dir / "figures" / "overlays.png",
        )
        figure_paths["overlays"] = "figures/overlays.png"
    if metrics_csv is None:
        candidate = Path(checkpoint).resolve().parent.parent / "metrics.csv"
        metrics_csv = candidate if candidate.is_file() else None
    if metrics_csv is not None and Path(metrics_csv).is_file():
        training_curves(metrics_csv, out_dir / "figures" / "curves.png")
        figure_paths["curves"] = "figures/curves.png"
    return figure_paths
