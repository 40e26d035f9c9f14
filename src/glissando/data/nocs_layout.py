"""NOCS splits: where each split's files live under the dataset root, its intrinsics and the
options that change its index (the layout of :mod:`glissando.data.nocs`'s module docstring;
docs/formats.md 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glissando.data.options import unknown_split

CAMERA_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
REAL_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
#: CAMERA val bottle whose mesh is broken (docs/formats.md 1.6): always skipped.
BROKEN_MODELS = frozenset({"02876657/d3b53f56b4a7b3b3c9f016d57db96408"})
#: CAMERA meshes are z-flipped relative to the NOCS frame (docs/formats.md 1.3).
CAMERA_MESH_FRAME = np.diag([1.0, 1.0, -1.0])
MIN_DEPTH_PIXELS = 64
MAX_BOX_WIDTH, MAX_BOX_HEIGHT = 600, 440


@dataclass(frozen=True)
class SplitLayout:
    """Where a split's files live, relative to the dataset root."""

    images: str
    models: str
    gts: str | None
    kind: str  # "camera" or "real"
    gts_prefix: str | None = None
    source: str = ""  # where the split's files come from (named in errors)


_NOCS_ARCHIVES = "the NOCS release (github.com/hughw19/NOCS_CVPR2019: {}, obj_models.zip)"
SPLITS: dict[str, SplitLayout] = {
    # NOCS has no gts/train; the synthetic generator writes one (handle visibility is read).
    "camera_train": SplitLayout(
        "CAMERA/train",
        "obj_models/train",
        "gts/train",
        "camera",
        "train",
        _NOCS_ARCHIVES.format("camera_train.zip") + " or `glissando generate`",
    ),
    "camera_val": SplitLayout(
        "CAMERA/val",
        "obj_models/val",
        "gts/val",
        "camera",
        "val",
        _NOCS_ARCHIVES.format("camera_val25K.zip, gts.zip") + " or `glissando generate`",
    ),
    "camera_test": SplitLayout(
        "CAMERA/test",
        "obj_models/test",
        "gts/test",
        "camera",
        "test",
        "`glissando generate` (the synthetic generator's held-out split)",
    ),
    "real_train": SplitLayout(
        "Real/train",
        "obj_models/real_train",
        None,
        "real",
        source=_NOCS_ARCHIVES.format("real_train.zip"),
    ),
    "real_test": SplitLayout(
        "Real/test",
        "obj_models/real_test",
        "gts/real_test",
        "real",
        "real_test",
        _NOCS_ARCHIVES.format("real_test.zip, gts.zip"),
    ),
}


def split_layout(split: str) -> SplitLayout:
    """The :class:`SplitLayout` of a split name (raises ``UserError`` listing the valid names)."""
    if split not in SPLITS:
        raise unknown_split("NOCS", split, SPLITS)
    return SPLITS[split]


@dataclass(frozen=True)
class IndexOptions:
    """Options that change the index (part of its cache key)."""

    spd_filter: bool = True
    use_spd_labels: bool = True
    max_reprojection_px: float = 3.0
    max_alignment_residual_m: float = 0.01
    check_color: bool = True  # open the colour PNG's header (exists, decodable, same size)


def model_files(root: Path, layout: SplitLayout, model_key: str) -> tuple[str, str | None]:
    """(mesh path, size file path) relative to root for a meta model key."""
    if layout.kind == "camera":
        base = f"{layout.models}/{model_key}"
        return f"{base}/model.obj", f"{base}/bbox.txt"
    return f"{layout.models}/{model_key}.obj", f"{layout.models}/{model_key}.txt"
