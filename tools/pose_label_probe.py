"""What the pose labels ask of a crop, measured without training (docs/results.md, "Why the pose
was not learned").

Usage: python tools/pose_label_probe.py [ROOT] [SPLIT] [MAX_SAMPLES]
(defaults: runs/demo/data, camera_train, 1500; the samples are a fixed random subset, as the demo's
64 x 64 masked crops).

Prints, per category:
- the crop's hidden position: the angle between the camera-frame (egocentric) and the allocentric
  rotation of each object, i.e. of the rotation taking the optical axis onto the crop centre's
  viewing ray (`glissando.model.heads.viewing_ray_quaternion`): an egocentric predictor cannot see
  it in the crop, so it is an irreducible rotation error of ``rotation_frame: camera``;
- the share of rotations the evaluation compares by the symmetry axis alone
  (`glissando.categories.rotation_symmetric`) and, among them, those that the old training target
  (``loss.symmetry: canonicalize``, which reads the ``symmetric`` flag only) trained as full
  rotations: mugs with a hidden handle, whose spin is label noise;
- the size and depth bound of masked crops (`glissando.synth.bounds`): the lowest expected scale
  error and, for these objects, the translation error left by the best constant size.
"""

from __future__ import annotations

import copy
import sys
from collections import defaultdict

import numpy as np
import torch

from glissando.categories import rotation_symmetric
from glissando.geometry import quaternion_to_matrix
from glissando.metrics import rotation_error_deg
from glissando.model import GlissandoConfig
from glissando.model.heads import viewing_ray_quaternion
from glissando.synth.bounds import scale_error_bound, translation_error_bound_cm
from glissando.train.config import DEFAULT_CONFIG
from glissando.train.data import build_dataset


def main(argv: list[str]) -> int:
    root = argv[0] if argv else "runs/demo/data"
    split = argv[1] if len(argv) > 1 else "camera_train"
    max_samples = int(argv[2]) if len(argv) > 2 else 1500
    model_config = GlissandoConfig.demo().replace(input_masked=True)
    data_cfg = copy.deepcopy(DEFAULT_CONFIG["data"])
    data_cfg["root"] = root
    dataset = build_dataset(data_cfg, split, model_config, training=False)
    order = np.random.default_rng(0).permutation(len(dataset))[:max_samples]
    rows: dict[str, list[dict]] = defaultdict(list)
    for index in order:
        sample = dataset[int(index)]
        K = torch.as_tensor(sample["K_crop"], dtype=torch.float64)[None]
        ray = quaternion_to_matrix(viewing_ray_quaternion(K, model_config.image_size))[0]
        rows[sample["category"]].append(
            {
                "hidden_deg": float(rotation_error_deg(ray.numpy(), np.eye(3))),
                "axis_only": bool(
                    rotation_symmetric(
                        sample["symmetric"], sample["category"], sample["handle_visible"]
                    )
                ),
                "flag": bool(sample["symmetric"]),
                "t": np.asarray(sample["t"], np.float64),
                "s": float(sample["s"]),
            }
        )
    print(f"# {root} {split}: {sum(map(len, rows.values()))} objects (64 x 64 masked crops)")
    header = (
        "| category | objects | hidden crop angle mean / median / share > 10 deg | "
        "compared by axis | of them trained as full rotations | scale-error bound | "
        "translation-error bound cm |"
    )
    print(header)
    print("|---|---:|---:|---:|---:|---:|---:|")
    for category in sorted(rows):
        items = rows[category]
        hidden = np.array([r["hidden_deg"] for r in items])
        axis_only = np.array([r["axis_only"] for r in items])
        noisy = np.array([r["axis_only"] and not r["flag"] for r in items])
        t = np.stack([r["t"] for r in items])
        s = np.array([r["s"] for r in items])
        bound_t = translation_error_bound_cm(t, s, category).mean()
        print(
            f"| {category} | {len(items)} | {hidden.mean():.1f} / {np.median(hidden):.1f} / "
            f"{100 * (hidden > 10).mean():.0f}% | {100 * axis_only.mean():.0f}% | "
            f"{100 * noisy.mean():.0f}% | {100 * scale_error_bound(category):.1f}% | "
            f"{bound_t:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
