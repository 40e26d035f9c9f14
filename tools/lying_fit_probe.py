"""Probe: does a checkpoint fit lying bottles and cans on the crops it was trained on?

Usage: python tools/lying_fit_probe.py CKPT DATA_ROOT [SPLIT] [MAX_SAMPLES]

Runs the model on up to ``MAX_SAMPLES`` (default 2100, seeded) crops of ``SPLIT`` (default
``camera_train``) as the evaluation builds them (no augmentation), with the category given, and
prints per category and mode (standing / lying / unknown, the rule of `pose_mode_probe`: a
bottle or can whose axis is more than 45 deg from its image's up direction, that of the image's
bowls, cameras, laptops and mugs among the drawn crops, is lying) the count, the median rotation
error (axis angle: bottles and cans are compared by their axis), the share under 30 deg and the
median angle between the predicted axis and the image's up direction (near 0 for a lying
object: predicted upright). Beside it, the projection check of the labels: the share of the
ground-truth cloud (``s R x + t`` through ``K_crop``) that lands on the crop's mask and the
median |cosine| between the projected axis and the mask's major axis (1: the label lies along
what the crop shows). docs/results.md, "Pose".
"""

from __future__ import annotations

import copy
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from glissando.metrics import rotation_error_deg
from glissando.train.config import DEFAULT_CONFIG
from glissando.train.data import build_dataset
from glissando.weights import load_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pose_mode_probe import ALWAYS_STANDING, axis_mode, image_up  # noqa: E402


def _label_agreement(sample) -> tuple[float, float]:
    """(share of the projected ground-truth cloud on the mask, |cos| projected axis vs mask)."""
    K = sample["K_crop"].double().numpy()
    R, t = sample["R"].double().numpy(), sample["t"].double().numpy()
    cam = float(sample["s"]) * sample["points"].double().numpy() @ R.T + t
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    mask = sample["mask"].numpy() > 0
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < mask.shape[1]) & (v >= 0) & (v < mask.shape[0])
    on_mask = np.zeros(len(u), bool)
    on_mask[ok] = mask[v[ok], u[ok]]
    ys, xs = np.nonzero(mask)
    _, vectors = np.linalg.eigh(np.cov(np.stack([xs, ys])))
    a, b = K @ t, K @ (t + 0.05 * R[:, 1])
    axis_2d = b[:2] / b[2] - a[:2] / a[2]
    axis_2d /= np.linalg.norm(axis_2d) + 1e-12
    return float(on_mask.mean()), float(abs(axis_2d @ vectors[:, -1]))


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    checkpoint, root = argv[0], argv[1]
    split = argv[2] if len(argv) > 2 else "camera_train"
    max_samples = int(argv[3]) if len(argv) > 3 else 2100
    model, _ = load_model(checkpoint)
    data_cfg = copy.deepcopy(DEFAULT_CONFIG["data"])
    data_cfg["root"] = root
    dataset = build_dataset(data_cfg, split, model.config, training=False)
    order = np.random.default_rng(0).permutation(len(dataset))[:max_samples]
    samples = [dataset[int(i)] for i in order]
    ups = defaultdict(list)
    for s in samples:
        if s["category"] in ALWAYS_STANDING:
            ups[s["image_id"]].append(s["R"][:, 1].double().numpy())
    rows = defaultdict(list)
    with torch.inference_mode():
        for start in range(0, len(samples), 64):
            chunk = samples[start : start + 64]
            out = model(
                torch.stack([s["image"] for s in chunk]),
                torch.stack([s["K_crop"] for s in chunk]),
                category_id=torch.tensor([s["category_id"] for s in chunk]),
            )
            for s, R_pred in zip(chunk, out.rotation, strict=True):
                if s["category"] not in ("bottle", "can"):
                    continue
                up = image_up(ups.get(s["image_id"], []))
                mode = axis_mode(s["R"][:, 1].double().numpy(), up)
                up_angle = float("nan")
                if up is not None:
                    predicted = R_pred[:, 1].double().numpy()
                    up_angle = float(np.degrees(np.arccos(np.clip(predicted @ up, -1.0, 1.0))))
                error = float(
                    rotation_error_deg(
                        R_pred.double().numpy(), s["R"].double().numpy(), symmetric=True
                    )
                )
                rows[(s["category"], mode)].append((error, up_angle, *_label_agreement(s)))
    print(f"# {checkpoint} on {split} of {root}: {len(samples)} crops drawn")
    print(
        "| category | mode | objects | rot. median (deg) | under 30 deg | predicted axis to up, "
        "median (deg) | label cloud on mask | label axis along mask |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for key in sorted(rows):
        e = np.array(rows[key])
        up = "-" if np.isnan(e[:, 1]).all() else f"{np.nanmedian(e[:, 1]):.1f}"
        print(
            f"| {key[0]} | {key[1]} | {len(e)} | {np.median(e[:, 0]):.1f} | "
            f"{100 * np.mean(e[:, 0] < 30):.0f}% | {up} | {e[:, 2].mean():.2f} | "
            f"{np.median(e[:, 3]):.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
