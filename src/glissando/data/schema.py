"""The one per-object sample that every loader yields, and its collation.

A sample is a plain ``dict`` (docs/internals.md):

==================  =====================  ==================================================
key                 type / shape           meaning
==================  =====================  ==================================================
``image``           float32 (3, H, W)      RGB crop in [0, 1] (no normalisation)
``K_crop``          float32 (3, 3)         intrinsics of the crop (pixel centres at integers)
``points``          float32 (N, 3)         canonical cloud, NOCS frame (absent for Objectron)
``R``               float32 (3, 3)         rotation, canonical -> OpenCV camera frame
``t``               float32 (3,)           translation, metres (object centre in the camera)
``s``               float32 ()             scale, metres (metric tight-bbox diagonal)
``category``        str                    category name (for example ``"mug"``)
``category_id``     int                    category id (NOCS: 1..6)
``instance_id``     str                    model / instance identifier
``symmetric``       bool                   shape symmetric about canonical +y
``handle_visible``  bool                   mug handle visible (True for other categories)
``image_id``        str                    image identifier (path relative to the root)
``crop_box``        float32 (4,)           crop box x0, y0, x1, y1, full-image pixel edges
``mask``            float32 (H, W)         visible-mask crop, 1 on the object
``hierarchy``       dict (optional)        ``{"fps": [(n_i,)], "group": [(n_i, k_i)]}`` int64
``nocs``            float32 (3, H, W)      (optional, NOCS ``nocs_maps``) centred canonical
                                           coordinates per pixel, 0 off the visible mask
==================  =====================  ==================================================

With the pose, ``x_cam = s * R @ x_can + t`` and projecting ``x_cam`` with ``K_crop`` lands on
the crop.

Bad samples: a dataset's ``__getitem__`` raises :class:`SampleError` on a corrupt or unusable
file. A DataLoader cannot recover from an exception raised inside a worker, so wrap the dataset in
:class:`SkipBadSamples` (which turns the error into a :class:`BadSample` marker) and collate with
:func:`skip_bad_collate` (which drops the markers and reports them in ``batch["skipped"]``, a list
of reasons, so that the training loop counts them in the main process).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

TENSOR_KEYS = ("image", "K_crop", "points", "R", "t", "s", "crop_box", "mask", "nocs")
STRING_KEYS = ("category", "instance_id", "image_id")
SCALAR_KEYS = ("category_id", "symmetric", "handle_visible")


class SampleError(RuntimeError):
    """A sample (or index entry) cannot be produced from the files: the message names the file.

    Raised by loaders and readers; long runs catch it, skip the sample and count the reason.
    """


def raise_first_problem(root: Path, problems: Sequence[dict[str, str]]) -> None:
    """Raise :class:`SampleError` for the first of an index's ``problems`` (if any), naming its
    file (``problem["file"]`` is relative to ``root``)."""
    if problems:
        first = problems[0]
        raise SampleError(f"{root / first['file']}: {first['reason']}")


def is_special_name(name: str) -> bool:
    """True for ``__dunder__`` names, which dataset wrappers must not forward to the dataset they
    wrap (``__getitems__``, ``__len__``, pickling hooks, ...)."""
    return name.startswith("__") and name.endswith("__")


@dataclasses.dataclass(frozen=True)
class BadSample:
    """Marker returned by :class:`SkipBadSamples` in place of a sample that raised SampleError."""

    index: int
    reason: str


class SkipBadSamples:
    """Dataset wrapper: ``__getitem__`` returns a :class:`BadSample` instead of raising.

    Use with ``DataLoader(SkipBadSamples(ds), collate_fn=skip_bad_collate, ...)``.
    Only :class:`SampleError` is caught: programming errors still surface.
    """

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        try:
            return self.dataset[index]
        except SampleError as err:
            return BadSample(int(index), str(err))

    def __getattr__(self, name: str):
        # Delegate (summary, categories, ...) to the wrapped dataset, but never a special name:
        # the DataLoader fetches whole batches through a dataset's ``__getitems__`` when it has
        # one, and a Subset's, forwarded here, would bypass this wrapper's skipping.
        if name == "dataset" or is_special_name(name):
            raise AttributeError(name)
        return getattr(self.dataset, name)


def _stack(values: list, key: str):
    import torch

    first = values[0]
    if isinstance(first, torch.Tensor):
        return torch.stack(values)
    if isinstance(first, np.ndarray) or np.isscalar(first):
        return torch.from_numpy(np.stack([np.asarray(v) for v in values]))
    raise TypeError(f"collate: cannot stack key {key!r} of type {type(first).__name__}")


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of samples into a batch.

    Arrays / tensors become tensors with a leading batch dimension ``B``; strings become lists of
    ``B`` strings; ints and bools become int64 / bool tensors of shape ``(B,)``; ``hierarchy``
    becomes ``{"fps": [(B, n_i)], "group": [(B, n_i, k_i)]}`` int64. Every sample must have the
    same keys and the same shapes (crop size, number of points).
    """
    import torch

    if len(samples) == 0:
        raise ValueError("collate: empty list of samples")
    keys = list(samples[0].keys())
    for i, sample in enumerate(samples):
        if set(sample.keys()) != set(keys):
            raise ValueError(
                f"collate: sample {i} has keys {sorted(sample)}, sample 0 has {sorted(keys)}"
            )
    batch: dict[str, Any] = {}
    for key in keys:
        values = [sample[key] for sample in samples]
        first = values[0]
        if key == "hierarchy":
            levels = len(first["fps"])
            batch[key] = {
                name: [
                    torch.from_numpy(np.stack([np.asarray(v[name][i]) for v in values])).long()
                    for i in range(levels)
                ]
                for name in ("fps", "group")
            }
        elif isinstance(first, str):
            batch[key] = list(values)
        elif isinstance(first, (bool, np.bool_)):
            batch[key] = torch.tensor([bool(v) for v in values], dtype=torch.bool)
        elif isinstance(first, (int, np.integer)):
            batch[key] = torch.tensor([int(v) for v in values], dtype=torch.int64)
        elif isinstance(first, float):
            batch[key] = torch.tensor(values, dtype=torch.float32)
        else:
            batch[key] = _stack(values, key)
    return batch


def skip_bad_collate(samples: Sequence[Any]) -> dict[str, Any] | None:
    """:func:`collate` that drops :class:`BadSample` markers (and ``None``).

    The batch gets ``batch["skipped"]``: the list of reasons of the dropped samples (empty when
    none), so that the caller can count them. Returns ``None`` when every sample was bad (the
    training loop skips such a batch).
    """
    good = [s for s in samples if s is not None and not isinstance(s, BadSample)]
    skipped = [
        s.reason if isinstance(s, BadSample) else "None sample"
        for s in samples
        if s is None or isinstance(s, BadSample)
    ]
    if not good:
        return None
    batch = collate(good)
    batch["skipped"] = skipped
    return batch


def to_tensor_sample(sample: dict[str, Any]) -> dict[str, Any]:
    """Convert the numpy arrays of a sample to torch tensors (strings and flags unchanged)."""
    import torch

    out = dict(sample)
    for key in TENSOR_KEYS:
        if key in out and isinstance(out[key], np.ndarray):
            out[key] = torch.from_numpy(np.ascontiguousarray(out[key]))
    return out
