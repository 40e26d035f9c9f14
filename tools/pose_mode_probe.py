"""Rotation errors of standing and lying objects, from an evaluation's results pickles.

Usage: python tools/pose_mode_probe.py RESULTS_FOLDER [RESULTS_FOLDER ...]

The generator lays 15% of its bottles and cans on their side (``glissando.synth.frames``); the
others, and every bowl, camera, laptop and mug, stand on the plane. Each image's up direction
(camera frame) is the mean rotated +y axis of its objects of the categories that always stand;
a bottle or can is *lying* when its axis is more than 45 degrees from that direction, *standing*
otherwise, and *unknown* in an image without a standing-only object. Prints per category and mode
the count, the mean and median rotation error (the evaluation's rule: `glissando.metrics.
rotation_error_deg` with `glissando.categories.rotation_symmetric`) and the share under 30 deg,
for the model's ``pred_RTs`` of every ``results_*.pkl`` (docs/results.md, "Pose").
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from glissando.categories import NOCS_CATEGORIES, NOCS_SYMMETRIC, rotation_symmetric
from glissando.io_pickle import restricted_load
from glissando.metrics import rotation_error_deg

#: Categories the generator never lays down: their axis is the image's up direction.
ALWAYS_STANDING = ("bowl", "camera", "laptop", "mug")
LYING_ANGLE_DEG = 45.0


def _axis(srt: np.ndarray) -> np.ndarray:
    rotation = np.asarray(srt, dtype=np.float64)[:3, :3]
    axis = rotation[:, 1]
    return axis / np.linalg.norm(axis)


def image_up(standing_axes: list[np.ndarray]) -> np.ndarray | None:
    """An image's up direction (unit, camera frame): the mean axis of its objects of the
    categories that always stand; None without one."""
    if not standing_axes:
        return None
    up = np.mean(standing_axes, axis=0)
    return up / np.linalg.norm(up)


def axis_mode(axis: np.ndarray, up: np.ndarray | None) -> str:
    """``lying`` where the unit ``axis`` is more than `LYING_ANGLE_DEG` from ``up``, else
    ``standing``; ``unknown`` without an up direction."""
    if up is None:
        return "unknown"
    angle = np.degrees(np.arccos(np.clip(float(axis @ up), -1.0, 1.0)))
    return "lying" if angle > LYING_ANGLE_DEG else "standing"


def image_modes(class_ids: np.ndarray, gt_srts: np.ndarray) -> list[str]:
    """``standing`` / ``lying`` / ``unknown`` for each ground-truth object of one image."""
    names = [NOCS_CATEGORIES[int(c) - 1] for c in class_ids]
    up = image_up([_axis(m) for m, n in zip(gt_srts, names, strict=True) if n in ALWAYS_STANDING])
    return [
        "standing" if name in ALWAYS_STANDING else axis_mode(_axis(srt), up)
        for srt, name in zip(gt_srts, names, strict=True)
    ]


def collect(folder: Path) -> dict[tuple[str, str], list[float]]:
    errors: dict[tuple[str, str], list[float]] = defaultdict(list)
    files = sorted(folder.glob("results_*.pkl"))
    if not files:
        raise SystemExit(f"{folder}: no results_*.pkl files (an evaluation's results folder)")
    for path in files:
        result = restricted_load(path)
        class_ids = np.asarray(result["gt_class_ids"])
        gt, pred = np.asarray(result["gt_RTs"]), np.asarray(result["pred_RTs"])
        handles = np.asarray(result["gt_handle_visibility"]).astype(bool)
        for k, mode in enumerate(image_modes(class_ids, gt)):
            name = NOCS_CATEGORIES[int(class_ids[k]) - 1]
            compared_by_axis = rotation_symmetric(name in NOCS_SYMMETRIC, name, handles[k])
            error = rotation_error_deg(gt[k][:3, :3], pred[k][:3, :3], bool(compared_by_axis))
            errors[(name, mode)].append(float(error))
    return errors


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    print("| results | category | mode | objects | rot. mean (deg) | median | under 30 deg |")
    print("|---|---|---|---:|---:|---:|---:|")
    for folder in map(Path, argv):
        errors = collect(folder)
        for name in NOCS_CATEGORIES:
            for mode in ("standing", "lying", "unknown"):
                values = np.asarray(errors.get((name, mode), []))
                if len(values) == 0:
                    continue
                print(
                    f"| {folder} | {name} | {mode} | {len(values)} | {values.mean():.1f} | "
                    f"{np.median(values):.1f} | {100 * np.mean(values < 30):.0f}% |"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
