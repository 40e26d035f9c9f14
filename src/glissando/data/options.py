"""What a caller asks of a dataset (:class:`DatasetOptions`) and the errors for split names.

The loaders (:mod:`glissando.data.nocs`, :mod:`glissando.data.pix3d`,
:mod:`glissando.data.objectron`) and the registry of their builders
(:mod:`glissando.data.registry`) both import this module, so no loader imports the registry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Mapping
from typing import Any

from glissando.errors import UserError

#: Where each option comes from in a training config (for error messages).
CONFIG_KEYS = {
    "image_size": "model.image_size",
    "num_points": "data.num_points",
    "categories": "data.categories",
    "augment": "data.augment",
    "occlusion": "data.occlusion",
    "occlusion_on": "data.occlusion_on",
    "mask_background": "model.input_masked",
    "hierarchy": "data.hierarchy_in_workers",
    "cache_windows": "data.cache_windows",
    "nocs_maps": "model.nocs_head",
}


@dataclasses.dataclass(frozen=True)
class DatasetOptions:
    """What a caller asks of a dataset; every loader honours each field or refuses it.

    Attributes:
        image_size: ``(H, W)`` of the crops (``GlissandoConfig.image_size``); None: the loader's
            default (NOCS and Objectron 128 x 128, Pix3D 192 x 256).
        num_points: canonical points per sample (0: no ``points``, no meshes read).
        categories: keep only these category names (None: all).
        augment: training augmentation (colour and crop-box jitter).
        occlusion: None or a block position of :data:`glissando.data.augment.OCCLUSIONS`.
        occlusion_on: ``"crop"`` (the block covers 1/3 of the object's crop) or ``"image"``
            (1/3 of the full frame, seen through the crop): :data:`augment.OCCLUSION_FRAMES`.
        mask_background: pixels outside the object's mask set to 0 (the paper's masked input).
        hierarchy: ``GlissandoConfig.hierarchy_spec()`` to compute the point hierarchy in the
            DataLoader workers, or None.
        cache_windows: keep each object's decoded pixels in memory (NOCS).
        training_filters: apply the filters that only shape training data (NOCS: Object-
            DeformNet's, dropping every image with a box wider than 600 or taller than 440 px
            and every instance with fewer than 64 valid-depth pixels). Evaluation turns them off:
            the official NOCS evaluation scores every visible ground-truth object. Pix3D and
            Objectron have no such filters (what they leave out are bad samples), so either
            value is honoured there.
        nocs_maps: add each crop's dense NOCS map (``nocs``, the target of
            ``GlissandoConfig.nocs_head``; NOCS only: Pix3D and Objectron have none).
    """

    image_size: tuple[int, int] | None = None
    num_points: int = 0
    categories: tuple[str, ...] | None = None
    augment: bool = False
    occlusion: str | None = None
    occlusion_on: str = "crop"
    mask_background: bool = False
    hierarchy: Mapping[str, Any] | None = None
    cache_windows: bool = False
    training_filters: bool = True
    nocs_maps: bool = False

    def requested(self) -> dict[str, Any]:
        """The options that differ from their defaults (what the caller asks for)."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) != f.default
        }

    def refuse(self, dataset: str, supported: Collection[str], why: Mapping[str, str]) -> None:
        """Raise ``UserError`` for the first requested option not in ``supported``, naming the
        option, its config key and ``why[option]`` (the reason the loader cannot honour it)."""
        for name, value in self.requested().items():
            if name not in supported:
                # Options set by a command rather than by the config have no key to name.
                key = f" (config key {CONFIG_KEYS[name]})" if name in CONFIG_KEYS else ""
                raise UserError(
                    f"the {dataset} loader cannot honour {name}={value!r}{key}: "
                    f"{why.get(name, 'not supported by this loader')}"
                )

    def square_side(self, dataset: str, default: int) -> int:
        """The side of square crops (``default`` when ``image_size`` is None); a non-square
        ``image_size`` is refused naming the dataset."""
        if self.image_size is None:
            return default
        height, width = (int(v) for v in self.image_size)
        if height != width:
            raise UserError(
                f"the {dataset} loader makes square crops; image_size (H, W) = "
                f"({height}, {width}) (config key model.image_size) is not square"
            )
        return height


def unknown_split(dataset: str, split: str, splits: Collection[str]) -> UserError:
    """The error for a split name a dataset does not have, listing the valid names."""
    return UserError(f"unknown {dataset} split {split!r}; valid splits: {', '.join(splits)}")
