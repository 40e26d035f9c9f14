"""Training data: datasets from a config's ``data`` section, the epoch sampler, the DataModule.

:func:`build_dataset` turns the config into :class:`glissando.data.options.DatasetOptions` and
goes through the registry's builders (evaluation uses the same function, with
``training=False``). :class:`GlissandoDataModule` concatenates the training splits, takes the
``max_*_samples`` subsets, wraps everything in ``SkipBadSamples`` and makes DataLoaders with an
:class:`EpochSampler`, whose per-epoch order a resumed run can fast-forward.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch

from glissando.data.options import DatasetOptions
from glissando.data.registry import (
    base_datasets,
    dataset_spec,
    subset,
)
from glissando.data.registry import build_dataset as build_registered_dataset
from glissando.data.samples import read_sample_list, select_samples
from glissando.data.schema import BadSample, SkipBadSamples, is_special_name, skip_bad_collate
from glissando.errors import UserError


def world_size(trainer_cfg: Mapping) -> int:
    """Processes of a run: ``trainer.devices x trainer.num_nodes`` (``auto`` / -1 count as 1)."""
    devices = trainer_cfg["devices"]
    devices = 1 if devices in ("auto", -1) else int(devices)
    return devices * int(trainer_cfg["num_nodes"])


def dataset_options(
    data_cfg: Mapping,
    model_config,
    training: bool,
    training_filters: bool = True,
    targets: bool = False,
):
    """The :class:`glissando.data.options.DatasetOptions` that a config's ``data`` section and
    its model ask of the loader, for training (``augment`` and the point hierarchy) or not.
    ``training_filters`` (:attr:`DatasetOptions.training_filters`): the loaders' filters of
    training data; on for training and its validation, off for evaluation. ``targets``: the
    samples feed the training loss (training and its validation), so they carry what only the
    loss reads (the dense NOCS maps of ``model.nocs_head``).

    ``num_points`` defaults to the model's for datasets with shapes; the hierarchy is computed in
    workers for training models with a point encoder when ``data.hierarchy_in_workers``.
    """
    spec = dataset_spec(data_cfg["dataset"])
    num_points = data_cfg["num_points"]
    if num_points is None:
        num_points = model_config.num_points if spec.has_shapes else 0
    hierarchy = None
    if training and data_cfg["hierarchy_in_workers"] and model_config.point_encoder and num_points:
        hierarchy = model_config.hierarchy_spec()
    categories = data_cfg["categories"]
    return DatasetOptions(
        image_size=tuple(model_config.image_size),
        num_points=int(num_points),
        categories=None if categories is None else tuple(categories),
        augment=bool(data_cfg["augment"]) and training,
        occlusion=data_cfg["occlusion"],
        occlusion_on=data_cfg["occlusion_on"],
        # The model's input convention, so training, evaluation and prediction agree.
        mask_background=bool(model_config.input_masked),
        hierarchy=hierarchy,
        cache_windows=bool(data_cfg["cache_windows"]),
        training_filters=bool(training_filters),
        nocs_maps=bool(targets and model_config.nocs_head),
    )


def build_dataset(
    data_cfg: Mapping,
    split: str,
    model_config,
    training: bool,
    training_filters: bool = True,
    targets: bool = False,
):
    """The dataset of one split of a config's ``data`` section, through the registry of
    :mod:`glissando.data.registry` (samples in the schema of docs/internals.md);
    ``training_filters`` and ``targets`` as in :func:`dataset_options`."""
    options = dataset_options(data_cfg, model_config, training, training_filters, targets)
    return build_registered_dataset(data_cfg["dataset"], data_cfg["root"], split, options)


def dataset_categories(dataset) -> list[str]:
    """Category names of a dataset in id order (``categories`` of the first loader under the
    wrappers; a sample's ``category_id`` k names entry k - 1)."""
    return list(next(base_datasets(dataset)).categories)


def sample_list_path(data_cfg: Mapping, value: str) -> Path:
    """A sample-list path of a ``data`` section: relative paths are relative to ``data.root``."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else Path(data_cfg["root"]) / path


def validation_samples(dataset, data_cfg: Mapping):
    """``dataset`` restricted to the samples of ``data.val_samples`` (unchanged when None)."""
    if not data_cfg.get("val_samples"):
        return dataset
    path = sample_list_path(data_cfg, data_cfg["val_samples"])
    listed = read_sample_list(path)
    if listed.get("split") != data_cfg["val_split"]:
        raise UserError(
            f"data.val_samples {path}: drawn from split {listed.get('split')!r}, but "
            f"data.val_split is {data_cfg['val_split']!r}"
        )
    return select_samples(dataset, listed, where=f"data.val_samples {path}")


#: Kernel width of `pose_balance_weights` (degrees between symmetry axes): poses closer than
#: this count as the same pose. Wide enough that the camera's elevation spread of upright
#: objects is one mode, narrow enough to keep a lying bottle apart from a standing one.
POSE_BALANCE_BANDWIDTH_DEG = 20.0
#: Cap of a sample's weight, as a multiple of its category's median weight: one stray pose
#: (a mislabelled or unique frame) is not drawn every batch.
POSE_BALANCE_MAX_RATIO = 10.0
#: Reference axes per category for the density (a random subset on large sets: the cost is
#: samples x references).
POSE_BALANCE_REFERENCES = 4000


def sample_rotations(dataset) -> tuple[np.ndarray, list[str]]:
    """Ground-truth rotations ``(N, 3, 3)`` and categories of every sample of ``dataset`` in its
    order, from the datasets' indexes (through ConcatDataset, Subset and SkipBadSamples), for
    ``data.pose_balance``; a dataset without an index of rotations is a UserError naming the
    option."""
    if isinstance(dataset, torch.utils.data.ConcatDataset):
        parts = [sample_rotations(part) for part in dataset.datasets]
        return (
            np.concatenate([p[0] for p in parts]),
            [c for p in parts for c in p[1]],
        )
    if isinstance(dataset, torch.utils.data.Subset):
        rotations, categories = sample_rotations(dataset.dataset)
        indices = list(dataset.indices)
        return rotations[indices], [categories[i] for i in indices]
    if isinstance(dataset, SkipBadSamples | EpochTaggedDataset):
        return sample_rotations(dataset.dataset)
    if not callable(getattr(dataset, "sample_rotations", None)):
        raise UserError(
            f"data.pose_balance: the {type(dataset).__name__} of data.dataset has no index of "
            "rotations to balance by (NOCS has one); set data.pose_balance: false"
        )
    return dataset.sample_rotations()


def pose_balance_weights(
    rotations,
    categories: list[str],
    bandwidth_deg: float = POSE_BALANCE_BANDWIDTH_DEG,
    max_ratio: float = POSE_BALANCE_MAX_RATIO,
    references: int = POSE_BALANCE_REFERENCES,
    seed: int = 0,
) -> torch.Tensor:
    """Sampling weights ``(N,)`` that draw every pose of a category about as often: the inverse
    of a kernel density of the sample's symmetry axis among its category's samples.

    The axis is the rotated canonical +y (the symmetry axis of bottles, bowls and cans, the up
    axis of the others: ``rotations[:, :, 1]``, camera frame), so a rare pose such as a lying
    bottle (the generator lays 15% of bottles and cans down) is drawn as often as the common
    upright one, while the spin about the axis, uniform in the data, stays unweighted. The
    kernel is von Mises-Fisher, ``exp(kappa (a . b - 1))`` with ``kappa = 1 / bandwidth^2``
    (radians). Weights are capped at ``max_ratio`` times the category's median and scaled so
    each category keeps its share of the draws (the category frequencies are unchanged).

    Args:
        rotations: ``(N, 3, 3)`` rotations canonical -> camera.
        categories: ``N`` category names.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"rotations must have shape (N, 3, 3), got {rotations.shape}")
    if len(categories) != len(rotations):
        raise ValueError(f"{len(categories)} categories for {len(rotations)} rotations")
    if not bandwidth_deg > 0 or not max_ratio >= 1:
        raise ValueError(
            f"need bandwidth_deg > 0 and max_ratio >= 1, got {bandwidth_deg}, {max_ratio}"
        )
    axes = rotations[:, :, 1]
    axes = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
    kappa = 1.0 / np.radians(bandwidth_deg) ** 2
    rng = np.random.default_rng(seed)
    weights = np.zeros(len(axes))
    names = np.asarray(categories, dtype=object)
    for category in sorted(set(categories)):
        members = np.flatnonzero(names == category)
        reference = axes[members]
        if len(members) > references:
            reference = reference[rng.choice(len(members), references, replace=False)]
        density = np.exp(kappa * (axes[members] @ reference.T - 1.0)).mean(axis=1)
        w = 1.0 / density
        w = np.minimum(w, max_ratio * np.median(w))
        weights[members] = w * len(members) / w.sum()
    return torch.as_tensor(weights, dtype=torch.float64)


class EpochSampler:
    """Indices of one epoch: a permutation seeded by ``(seed, epoch)`` (or ``0..n-1``), padded to a
    multiple of ``world`` by repeating its start, of which rank ``r`` takes ``r, r + world, ...``
    (the order of ``torch.utils.data.DistributedSampler``).

    ``skip(epoch, n)`` makes the next iteration of that epoch start at its ``n``-th index, so a run
    resumed mid-epoch sees exactly the samples the killed run had not reached. ``len`` stays the
    full epoch length (Lightning counts the batches already done).

    With ``weights`` (``(size,)``, shuffle only) an epoch is ``size`` draws with replacement,
    each index with probability proportional to its weight (``data.pose_balance``), seeded
    as the permutation.

    With ``tag_epoch`` it yields ``epoch * size + index`` instead of ``index``, for an
    :class:`EpochTaggedDataset`: the augmentation of a sample then changes from epoch to epoch also
    in persistent DataLoader workers, whose dataset copies never see the main process's epoch.
    """

    def __init__(
        self,
        size: int,
        shuffle: bool,
        seed: int,
        rank: int = 0,
        world: int = 1,
        tag_epoch: bool = False,
        weights: torch.Tensor | None = None,
    ):
        self.size, self.shuffle, self.seed = int(size), bool(shuffle), int(seed)
        if weights is not None:
            weights = torch.as_tensor(weights, dtype=torch.float64)
            if not self.shuffle:
                raise ValueError("EpochSampler: weights need shuffle=True")
            if weights.shape != (self.size,) or not bool((weights >= 0).all()):
                raise ValueError(
                    f"EpochSampler: weights must be ({self.size},) and >= 0, "
                    f"got {tuple(weights.shape)}"
                )
            if self.size and not float(weights.sum()) > 0:
                raise ValueError("EpochSampler: the weights sum to zero")
        self.weights = weights
        self.rank, self.world = int(rank), int(world)
        self.tag_epoch = bool(tag_epoch)
        self.epoch = 0
        self._skip_epoch, self._skip = -1, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def skip(self, epoch: int, count: int) -> None:
        self._skip_epoch, self._skip = int(epoch), int(count)

    def indices(self) -> list[int]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            if self.weights is not None and self.size:
                order = torch.multinomial(
                    self.weights, self.size, replacement=True, generator=generator
                ).tolist()
            else:
                order = torch.randperm(self.size, generator=generator).tolist()
        else:
            order = list(range(self.size))
        total = -(-self.size // self.world) * self.world
        order = (order * (total // max(len(order), 1) + 1))[:total] if order else []
        return order[self.rank :: self.world]

    def __iter__(self):
        order = self.indices()
        if self.epoch == self._skip_epoch:
            order = order[self._skip :]
        if self.tag_epoch:
            offset = self.epoch * self.size
            order = [offset + i for i in order]
        return iter(order)

    def __len__(self) -> int:
        return -(-self.size // self.world)


def set_dataset_epoch(dataset, epoch: int) -> None:
    """Call ``set_epoch(epoch)`` on every dataset under ``dataset`` (`base_datasets`) that has
    one: the augmentation stream of the loaders."""
    for inner in base_datasets(dataset):
        if callable(getattr(inner, "set_epoch", None)):
            inner.set_epoch(epoch)


class EpochTaggedDataset:
    """Dataset wrapper for the keys of ``EpochSampler(tag_epoch=True)``: key ``epoch * n + i`` ->
    ``dataset[i]`` after `set_dataset_epoch` (only when the epoch changed)."""

    def __init__(self, dataset):
        self.dataset = dataset
        self._epoch = None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: int):
        epoch, index = divmod(int(key), len(self.dataset))
        if epoch != self._epoch:
            set_dataset_epoch(self.dataset, epoch)
            self._epoch = epoch
        return self.dataset[index]

    def __getattr__(self, name: str):
        # Delegate (categories, summary, ...) to the wrapped dataset, never a special name: a
        # forwarded ``__getitems__`` (torch's Subset has one) would make the DataLoader fetch
        # the epoch-tagged keys from the wrapped dataset directly (IndexError from epoch 1 on).
        if name == "dataset" or is_special_name(name):
            raise AttributeError(name)
        return getattr(self.dataset, name)


class GlissandoDataModule(pl.LightningDataModule):
    """Train / val DataLoaders over any registered dataset named by ``config["data"]``; bad
    samples are skipped and counted (``batch["skipped"]``).

    ``trainer.batch_size`` is the global batch; each of the ``devices x num_nodes`` processes
    loads ``batch_size / world_size`` samples (Lightning adds the DistributedSampler).
    """

    def __init__(self, config: Mapping, model_config):
        super().__init__()
        self.model_config = model_config
        self.data_cfg = dict(config["data"])
        self.seed = int(config["seed"])
        world = world_size(config["trainer"])
        batch = int(config["trainer"]["batch_size"])
        if batch % world:
            raise UserError(
                f"trainer.batch_size={batch} is the global batch: it must be divisible by "
                f"devices x num_nodes = {world}"
            )
        self.per_device_batch = batch // world
        self.train_set = None
        self.val_set = None

    def setup(self, stage: str | None = None):
        if self.train_set is None:
            parts = [
                build_dataset(self.data_cfg, split, self.model_config, training=True, targets=True)
                for split in self.data_cfg["train_splits"]
            ]
            train = parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)
            train = subset(train, self.data_cfg["max_train_samples"], self.seed)
            if len(train) == 0:
                raise UserError(
                    f"training splits {self.data_cfg['train_splits']} under "
                    f"{self.data_cfg['root']} hold no samples"
                )
            self.train_set = SkipBadSamples(train)
        if self.val_set is None and self.data_cfg.get("val_split"):
            val = build_dataset(
                self.data_cfg,
                self.data_cfg["val_split"],
                self.model_config,
                training=False,
                targets=True,
            )
            val = validation_samples(val, self.data_cfg)
            val = subset(val, self.data_cfg["max_val_samples"], self.seed + 1)
            self.val_set = SkipBadSamples(val) if len(val) else None

    def _loader(self, dataset, shuffle: bool, training: bool):
        workers = int(self.data_cfg["num_workers"])
        trainer = self.trainer  # None outside a Trainer
        world = 1 if trainer is None else int(trainer.world_size)
        rank = 0 if trainer is None else int(trainer.global_rank)
        # Our own sampler: a seeded permutation per epoch, split across ranks (Lightning's
        # automatic DistributedSampler always shuffles training data), which a resumed run
        # can fast-forward to the batch it stopped at (see GlissandoLightningModule).
        weights = None
        if training and shuffle and self.data_cfg["pose_balance"]:
            rotations, categories = sample_rotations(dataset)
            weights = pose_balance_weights(rotations, categories, seed=self.seed)
        sampler = EpochSampler(
            len(dataset), shuffle, self.seed, rank, world, training, weights=weights
        )
        if training:
            dataset = EpochTaggedDataset(dataset)
            module = None if trainer is None else trainer.lightning_module
            resume = None if module is None else module.resume_position
            if resume is not None:
                sampler.set_epoch(resume["epoch"])
                sampler.skip(resume["epoch"], resume["batches"] * self.per_device_batch)
        return torch.utils.data.DataLoader(
            dataset,
            batch_size=self.per_device_batch,
            sampler=sampler,
            num_workers=workers,
            collate_fn=skip_bad_collate,
            drop_last=training and shuffle and len(sampler) > self.per_device_batch,
            persistent_workers=workers > 0,
            pin_memory=torch.cuda.is_available(),
            # Worker seeds from a private generator: creating a loader iterator never draws
            # from the global RNG (whose state checkpoints carry for the VAE's noise).
            generator=torch.Generator().manual_seed(self.seed),
        )

    def train_dataloader(self):
        return self._loader(self.train_set, bool(self.data_cfg["shuffle"]), training=True)

    def val_dataloader(self):
        if self.val_set is None:
            return []
        return self._loader(self.val_set, False, training=False)


def fit_pose_prior(
    dataset,
    num_categories: int,
    image_size: tuple[int, int],
    max_samples: int = 1000,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The category means of `GlissandoConfig.pose_prior` from up to ``max_samples`` training
    samples (a fixed random order): ``log_scale (C,)`` = mean ``log s`` (log metres) and
    ``translation (C, 3)`` = mean ``(du, dv, log z S / f)`` of
    `glissando.model.encode_translation` in the sample's crop; class ``k`` = ``category_id k +
    1``. A bad sample is skipped; a category without samples is an error naming it."""
    from glissando.model import encode_translation

    order = np.random.default_rng(seed).permutation(len(dataset))[:max_samples]
    log_scales: list[list[float]] = [[] for _ in range(num_categories)]
    params: list[list[torch.Tensor]] = [[] for _ in range(num_categories)]
    for index in order:
        sample = dataset[int(index)]
        if isinstance(sample, BadSample):  # SkipBadSamples' marker: one bad file, skipped
            continue
        k = int(sample["category_id"]) - 1
        if not 0 <= k < num_categories:
            raise UserError(
                f"pose prior: sample {sample.get('image_id', index)} has category_id {k + 1}, "
                f"outside 1..{num_categories} (model.num_categories)"
            )
        t = torch.as_tensor(sample["t"], dtype=torch.float64).reshape(1, 3)
        K = torch.as_tensor(sample["K_crop"], dtype=torch.float64).reshape(1, 3, 3)
        params[k].append(encode_translation(t, K, image_size)[0])
        log_scales[k].append(math.log(float(sample["s"])))
    missing = [k + 1 for k in range(num_categories) if not log_scales[k]]
    if missing:
        raise UserError(
            f"pose prior (model.pose_prior): no training samples of category_id {missing} "
            f"among {len(order)} samples; every category of the model (model.num_categories) "
            "needs training samples (check data.categories)"
        )
    log_scale = torch.tensor([sum(v) / len(v) for v in log_scales], dtype=torch.float32)
    translation = torch.stack([torch.stack(v).mean(dim=0) for v in params]).float()
    return log_scale, translation
