"""Category names, ids and symmetries of the datasets, and the rule that decides when a rotation
is compared by its symmetry axis only (docs/conventions.md, "Categories and symmetry").

Category ids are 1-based, in the order of each tuple (0 is background / distractor in NOCS).
A category in :data:`SYMMETRIC_CATEGORIES` has a shape symmetric about its canonical +y axis:
training canonicalises its ground-truth rotation
(:func:`glissando.geometry.canonicalize_symmetric_rotation`) and evaluation compares only the y
axes. A mug is symmetric for evaluation only when its handle is
hidden (NOCS evaluation, docs/formats.md, "NOCS evaluation"): :func:`rotation_symmetric` is the one
place that rule lives, used by validation, evaluation and the NOCS mAP.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: NOCS categories in class-id order (docs/formats.md, "NOCS").
NOCS_CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
#: ShapeNet synset of each NOCS category (the folder names of ``obj_models/<split>/``).
NOCS_SYNSETS: dict[str, str] = {
    "bottle": "02876657",
    "bowl": "02880940",
    "camera": "02942699",
    "can": "02946921",
    "laptop": "03642806",
    "mug": "03797390",
}
#: NOCS categories symmetric about canonical +y (the mug only with a hidden handle).
NOCS_SYMMETRIC = frozenset({"bottle", "bowl", "can"})
#: Pix3D categories in the id order of the Mesh R-CNN split files (no symmetric ones declared).
PIX3D_CATEGORIES = ("bed", "bookcase", "chair", "desk", "misc", "sofa", "table", "tool", "wardrobe")
#: Objectron categories (ids in this order) and those symmetric about the vertical axis.
OBJECTRON_CATEGORIES = (
    "bike",
    "book",
    "bottle",
    "camera",
    "cereal_box",
    "chair",
    "cup",
    "laptop",
    "shoe",
)
OBJECTRON_SYMMETRIC = frozenset({"bottle", "cup"})
#: Every category symmetric about canonical +y, over all datasets.
SYMMETRIC_CATEGORIES = NOCS_SYMMETRIC | OBJECTRON_SYMMETRIC
#: The category whose symmetry depends on a visible handle.
HANDLE_CATEGORY = "mug"


def category_id(categories: Sequence[str], name: str) -> int:
    """The 1-based id of ``name`` in ``categories``; 0 when it is not one of them."""
    return categories.index(name) + 1 if name in categories else 0


def rotation_symmetric(symmetric, category, handle_visible) -> np.ndarray:
    """Whether a rotation is compared by its y axis only: the shape is symmetric about y, or it
    is a mug whose handle is not visible.

    Args:
        symmetric: bool or ``(B,)`` bools (the sample's ``symmetric`` flag; torch tensors too).
        category: a category name or ``B`` names.
        handle_visible: bool or ``(B,)`` bools.
    Returns:
        ``np.ndarray`` of bool, shape ``()`` or ``(B,)``.
    """
    symmetric = np.asarray(_plain(symmetric), dtype=bool)
    visible = np.asarray(_plain(handle_visible), dtype=bool)
    return _compared_by_axis(symmetric, _is_handle_category(category), visible)


def _is_handle_category(category) -> np.ndarray:
    return (np.asarray(category, dtype=object) == HANDLE_CATEGORY).astype(bool)


def _compared_by_axis(symmetric, mug, visible):
    # The rule itself, for numpy and torch bool arrays alike.
    return symmetric | (mug & ~visible)


def rotation_symmetric_tensor(symmetric, category, handle_visible):
    """`rotation_symmetric` for torch tensors, on their device without a host synchronisation
    (the training loss on an accelerator): ``symmetric``, ``handle_visible`` ``(B,)`` bool
    tensors on one device, ``category`` ``B`` names (host strings) -> ``(B,)`` bool tensor."""
    import torch

    mug = torch.as_tensor(_is_handle_category(category).reshape(-1), device=symmetric.device)
    visible = handle_visible.bool().reshape(-1)
    return _compared_by_axis(symmetric.bool().reshape(-1), mug, visible)


def _plain(value):
    """A torch tensor as a numpy array (anything else unchanged)."""
    return value.detach().cpu().numpy() if hasattr(value, "detach") else value
