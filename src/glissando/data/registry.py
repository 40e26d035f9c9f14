"""The registry of dataset builders: the one way from a dataset name, a root, a split and
options to a ``torch.utils.data.Dataset`` (docs/internals.md, "Dataset builders").

Contract of a builder, ``builder(root: Path, split: str, options: DatasetOptions) -> Dataset``:

- ``split`` names concrete files (:attr:`DatasetSpec.splits` lists the names; each loader's
  module docstring says which files); an unknown name raises ``UserError`` listing the valid
  ones, and a split whose files are missing raises ``UserError`` naming the missing path and
  where those files come from;
- every field of :class:`DatasetOptions` that differs from its default is honoured, or the builder
  raises ``UserError`` naming the option (:meth:`DatasetOptions.refuse`): nothing a caller asks
  for is dropped silently;
- the dataset yields samples in the schema of :mod:`glissando.data.schema` and raises
  :class:`glissando.data.schema.SampleError` for a bad sample (wrap it in ``SkipBadSamples``).

Training (:mod:`glissando.train.data`), evaluation, ``glissando data check`` and the tools all go
through :func:`build_dataset`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from glissando.data.options import DatasetOptions
from glissando.errors import UserError


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """A registered dataset: its builder, its split names and whether it has shapes."""

    name: str
    builder: Callable[[Path, str, DatasetOptions], Any]
    splits: tuple[str, ...]
    has_shapes: bool
    summary: str


def _registry() -> dict[str, DatasetSpec]:
    # Imported here: the loaders import torch; importing glissando.data must not.
    from glissando.data import nocs, nocs_layout, objectron, pix3d

    return {
        "nocs": DatasetSpec(
            "nocs",
            nocs.build_nocs_dataset,
            tuple(nocs_layout.SPLITS),
            True,
            "NOCS CAMERA / REAL275 layout (also the synthetic generator's output)",
        ),
        "pix3d": DatasetSpec(
            "pix3d",
            pix3d.build_pix3d_dataset,
            tuple(pix3d.SPLITS),
            True,
            "Pix3D with the Mesh R-CNN S1 / S2 split files",
        ),
        "objectron": DatasetSpec(
            "objectron",
            objectron.build_objectron_dataset,
            objectron.SPLITS,
            False,
            "Objectron tf.Example records (pose and box size, no shapes)",
        ),
    }


#: Dataset names accepted by :func:`build_dataset` (``data.dataset`` in a config).
DATASETS = ("nocs", "pix3d", "objectron")


def dataset_spec(name: str) -> DatasetSpec:
    """The :class:`DatasetSpec` of ``name`` (``UserError`` listing the known names)."""
    if name not in DATASETS:
        raise UserError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    return _registry()[name]


def build_dataset(name: str, root: str | Path, split: str, options: DatasetOptions):
    """The dataset ``name`` at ``root``, split ``split``, with ``options`` (module docstring)."""
    spec = dataset_spec(name)
    root = Path(root)
    if not root.exists():
        raise UserError(f"{root}: {name} dataset root not found")
    return spec.builder(root, split, options)


def subset(dataset, max_samples: int | None, seed: int):
    """The first ``max_samples`` of a fixed random permutation (all samples when None)."""
    if max_samples is None or max_samples >= len(dataset):
        return dataset
    import torch

    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(dataset), generator=generator)[: int(max_samples)].sort().values
    return torch.utils.data.Subset(dataset, order.tolist())


def base_datasets(dataset):
    """The datasets under wrappers, in order: through ``.datasets`` (ConcatDataset) and
    ``.dataset`` (Subset, SkipBadSamples, EpochTaggedDataset)."""
    if hasattr(dataset, "datasets"):
        for part in dataset.datasets:
            yield from base_datasets(part)
    elif hasattr(dataset, "dataset"):
        yield from base_datasets(dataset.dataset)
    else:
        yield dataset
