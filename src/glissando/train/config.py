"""Training configuration: the ``configs/*.yaml`` format, ``--set`` overrides and validation.

A config is a YAML file with the sections of :data:`DEFAULT_CONFIG`; a file may name a ``base:``
file (relative to itself) whose values it overrides. Every value can then be overridden with
dotted keys (``trainer.max_epochs=3 model.latent_dim=64``; values parsed as YAML). Unknown keys
are an error. The ``model`` section is a ``GlissandoConfig`` preset plus field overrides, built
and checked by ``GlissandoConfig`` itself (:func:`model_config_from`); the ``loss`` section is a
:class:`glissando.losses.LossConfig`; ``data`` becomes the dataset options of
:func:`glissando.train.data.dataset_options`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from glissando.errors import UserError

#: Every key a config may set (``model`` takes any GlissandoConfig field besides ``preset``).
DEFAULT_CONFIG: dict[str, Any] = {
    "name": "run",
    "seed": 0,
    "model": {"preset": "paper"},
    "data": {
        "dataset": "nocs",  # nocs | pix3d | objectron
        "root": "data/NOCS",
        "train_splits": ["camera_train"],
        "val_split": "camera_val",
        "categories": None,  # None: every category of the dataset
        "num_points": None,  # None: the model's num_points
        "max_train_samples": None,  # cap (first samples of a fixed random order); None: all
        "max_val_samples": None,
        # A sample-list file (glissando.data.samples; relative paths are relative to data.root)
        # naming the validation samples: the ablation protocol's 3 x 200 objects.
        "val_samples": None,
        "num_workers": 2,
        "hierarchy_in_workers": True,  # FPS / ball query in DataLoader workers (docs/internals.md)
        "occlusion": None,  # occlusion option of the loader, for studies
        "occlusion_on": "crop",  # crop | image: the block's 1/3 is of the crop or the frame
        "augment": False,
        # Keep each object's decoded pixels in the workers (NOCS; decoded once, not per epoch):
        # for small sets trained for many epochs (memory: docs/training.md).
        "cache_windows": False,
        "shuffle": True,  # shuffle the training set every epoch
        # Draw rare poses (a lying bottle) as often as common ones: weights from the density of
        # the symmetry axis per category (glissando.train.data.pose_balance_weights; NOCS)
        "pose_balance": False,
    },
    "loss": {
        "shape": "emd",
        "emd_method": "auction",
        "emd_cpu_path": None,  # None: fastest CPU auction; torch: the GPU code (on CPU tensors)
        "w_shape": 1.0,
        "w_kld": 100.0,
        "w_pose": 100.0,
        "w_scale": 10.0,
        "w_category": 0.0,  # auxiliary category cross-entropy (needs model.num_categories)
        "symmetry": "canonicalize",
        "pose_form": "coupled",  # coupled (per-point loss on the scaled points) | decoupled
        "rotation_weight": 1.0,  # decoupled only: factor on the rotation part
        # per_point (the paper: rotation inside the pose term) | axes (its own term, the
        # evaluation's symmetry rule; needs pose_form=decoupled), weighted by w_rotation
        "rotation_loss": "per_point",
        "w_rotation": 1.0,
        # dense NOCS-map term of model.nocs_head (NOCS datasets: their _coord.png maps)
        "w_nocs": 0.0,
    },
    "optim": {
        "optimizer": "adam",  # adam | adamw | sgd
        "lr": 1.0e-4,
        "weight_decay": 0.0,
        "milestones": [],  # epochs at which the lr is multiplied by the matching gamma
        "gammas": [],
        "warmup_steps": 0,  # linear warm-up from lr/100 over this many optimizer steps
        # adam / adamw as one fused kernel over all parameters (auto: where this torch has it
        # for the parameters' device) instead of ~6 small ops per parameter tensor.
        "fused": "auto",
    },
    "trainer": {
        "max_epochs": 10,
        "max_steps": -1,
        "batch_size": 32,  # global batch size: divided by devices x num_nodes
        "accelerator": "auto",
        "devices": 1,
        "num_nodes": 1,
        "strategy": "auto",
        "precision": "32-true",
        "gradient_clip_val": None,
        "sync_batchnorm": False,  # DDP: global BatchNorm statistics (model.image_norm=batch)
        "log_every_n_steps": 10,
        "checkpoint_every_n_steps": 500,
        # Keep a checkpoint of these optimizer steps too (checkpoints/step_NNNNNNN.ckpt): the
        # points of a budget curve from one run.
        "save_at_steps": [],
        "val_every_n_epochs": 1,
        "limit_val_batches": 1.0,
        "monitor": "val/chamfer_x1000",
        "monitor_mode": "min",
        "progress_bar": "auto",  # auto (tqdm on a terminal, else text lines) | tqdm | text | none
        "deterministic": False,
        # The image batch in channels-last (NHWC) layout for oneDNN's CPU convolutions (auto: on
        # CPU tensors only). Off by default: on the AVX2 CPU of 2026-12-22 it made the demo's
        # backward pass 27% slower (benchmarks/bench_train_step.py, docs/results.md).
        "channels_last": False,
    },
}

#: ``model.preset`` values: GlissandoConfig class methods.
MODEL_PRESETS = ("paper", "pix3d", "demo", "tiny")


def _deep_merge(base: dict, override: Mapping, where: str, known: dict | None) -> dict:
    """Merge ``override`` into a copy of ``base``; keys must exist in ``known`` (None: any)."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        path = f"{where}.{key}" if where else str(key)
        if known is not None and key not in known and not (where == "model"):
            raise UserError(f"unknown config key {path!r} (known: {', '.join(sorted(known))})")
        sub_known = known.get(key) if isinstance(known, dict) else None
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(
                merged[key], value, path, sub_known if isinstance(sub_known, dict) else None
            )
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise UserError(f"{path}: cannot read config ({err.strerror})") from err
    except UnicodeDecodeError as err:
        raise UserError(f"{path}: not a YAML text file (byte {err.start} is not UTF-8)") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise UserError(f"{path}: not valid YAML ({err})") from err
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise UserError(f"{path}: a config must be a YAML mapping, got {type(data).__name__}")
    return data


def _load_with_bases(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise UserError(f"{path}: circular 'base:' chain {' -> '.join(map(str, seen + (path,)))}")
    data = _read_yaml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise UserError(f"{path}: 'base' must be a file name, got {base!r}")
    base_data = _load_with_bases((path.parent / base), seen + (path,))
    return _deep_merge(base_data, data, "", None)


_SCIENTIFIC = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def parse_overrides(items: Iterable[str]) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (values parsed as YAML)."""
    tree: dict = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"--set {item!r}: expected KEY=VALUE with a dotted KEY")
        key, text = item.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise UserError(f"--set {item!r}: empty key")
        try:
            value = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as err:
            raise UserError(f"--set {item!r}: value is not valid YAML ({err})") from err
        if isinstance(value, str) and _SCIENTIFIC.match(value.strip()):
            value = float(value)  # YAML 1.1 reads "1e-3" as a string; users mean a number
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {item!r}: {part!r} was already given a value")
        node[parts[-1]] = value
    return tree


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


#: Value rules of the scalar keys (checked before any work, so that a bad value fails at once,
#: not minutes later inside Lightning): (test, what the message says is expected).
VALUE_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    # Below 2**32: the seed is handed to numpy, torch and Lightning, which take 32-bit seeds.
    "seed": (lambda v: _is_int(v) and 0 <= v < 2**32, "an integer in 0 .. 2**32 - 1"),
    "name": (lambda v: isinstance(v, str) and v != "" and "/" not in v, "a name without '/'"),
    "data.root": (lambda v: isinstance(v, str | os.PathLike) and str(v) != "", "a folder path"),
    "data.num_points": (lambda v: v is None or (_is_int(v) and v >= 1), "null or an integer >= 1"),
    "data.max_train_samples": (lambda v: v is None or (_is_int(v) and v >= 1), "null or >= 1"),
    "data.max_val_samples": (lambda v: v is None or (_is_int(v) and v >= 1), "null or >= 1"),
    # At most 1024: each worker is a process with its own copy of the dataset, and 2e9 would
    # fork processes until the machine gave out (more than any machine's cores anyway).
    "data.num_workers": (lambda v: _is_int(v) and 0 <= v <= 1024, "an integer in 0 .. 1024"),
    "data.hierarchy_in_workers": (lambda v: isinstance(v, bool), "true or false"),
    "data.augment": (lambda v: isinstance(v, bool), "true or false"),
    "data.cache_windows": (lambda v: isinstance(v, bool), "true or false"),
    "data.shuffle": (lambda v: isinstance(v, bool), "true or false"),
    "data.pose_balance": (lambda v: isinstance(v, bool), "true or false"),
    # A finite number, not a bool (true reached Adam as lr 1.0) nor .inf.
    "optim.lr": (lambda v: _is_number(v) and v > 0, "a number > 0"),
    "optim.weight_decay": (lambda v: _is_number(v) and v >= 0, "a number >= 0"),
    "optim.warmup_steps": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "optim.milestones": (
        lambda v: isinstance(v, list) and all(_is_int(m) and m >= 0 for m in v),
        "a list of epochs (integers >= 0)",
    ),
    "optim.gammas": (
        lambda v: isinstance(v, list) and all(_is_number(g) and g > 0 for g in v),
        "a list of numbers > 0",
    ),
    # At most 2**31 - 1: a batch holds at most the whole training set, and 10**30 overflowed
    # the sampler's C integer (islice) once training started.
    "trainer.batch_size": (lambda v: _is_int(v) and 1 <= v < 2**31, "an integer in 1 .. 2**31 - 1"),
    # Not ``v in ("auto", -1)``: -1.0 == -1 passed that and reached Lightning as a float.
    "trainer.devices": (
        lambda v: v == "auto" or (_is_int(v) and (v >= 1 or v == -1)),
        "auto, -1 (every GPU) or an integer >= 1",
    ),
    "trainer.num_nodes": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "trainer.checkpoint_every_n_steps": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "trainer.save_at_steps": (
        lambda v: isinstance(v, list) and all(_is_int(m) and m >= 1 for m in v),
        "a list of optimizer steps (integers >= 1)",
    ),
    "trainer.log_every_n_steps": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "trainer.max_epochs": (lambda v: _is_int(v) and (v >= 1 or v == -1), "an integer >= 1 or -1"),
    "trainer.max_steps": (lambda v: _is_int(v) and (v >= 1 or v == -1), "an integer >= 1 or -1"),
    "trainer.gradient_clip_val": (lambda v: v is None or (_is_number(v) and v > 0), "null or > 0"),
    "trainer.sync_batchnorm": (lambda v: isinstance(v, bool), "true or false"),
    "trainer.val_every_n_epochs": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "trainer.limit_val_batches": (
        lambda v: (_is_int(v) and v >= 0) or (_is_number(v) and 0 <= v <= 1),
        "a fraction in [0, 1] or a number of batches",
    ),
    "trainer.monitor": (lambda v: isinstance(v, str) and v != "", "a logged metric name"),
    "trainer.deterministic": (lambda v: isinstance(v, bool), "true or false"),
}

#: Lightning's precision names (and their short forms), accepted as given.
PRECISIONS = ("64-true", "32-true", "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64", "32",
              "16", "bf16", 64, 32, 16)  # fmt: skip


def check_values(config: dict, source: str = "config") -> None:
    """Raise `UserError` naming the key for any scalar value outside `VALUE_RULES`."""
    for key, (test, expected) in VALUE_RULES.items():
        node: Any = config
        for part in key.split("."):
            node = node[part]
        if not test(node):
            raise UserError(f"{source}: {key} must be {expected}, got {node!r}")


def _gpu() -> bool:
    """Whether Lightning's ``accelerator: auto`` finds a GPU (CUDA or Apple MPS) here."""
    import torch

    return torch.cuda.is_available() or torch.backends.mps.is_available()


def check_trainer_choices(trainer: Mapping, source: str = "config") -> None:
    """Precision, accelerator and strategy: names Lightning knows, on hardware this machine has."""
    from lightning.pytorch.accelerators import AcceleratorRegistry
    from lightning.pytorch.strategies import StrategyRegistry

    precision = trainer["precision"]
    # By type as well: 16.0 == 16 passed ``in PRECISIONS`` and Lightning failed on it
    # ("No precision set").
    if not any(precision == p and type(precision) is type(p) for p in PRECISIONS):
        raise UserError(
            f"{source}: trainer.precision must be one of "
            f"{', '.join(str(p) for p in PRECISIONS[:6])}, got {precision!r}"
        )
    accelerators = sorted(AcceleratorRegistry.available_accelerators() | {"auto", "gpu"})
    accelerator = trainer["accelerator"]
    if accelerator not in accelerators:
        raise UserError(
            f"{source}: trainer.accelerator must be one of {', '.join(accelerators)}, "
            f"got {accelerator!r}"
        )
    if accelerator in ("gpu", "cuda", "mps"):
        from glissando.devices import resolve_device

        resolve_device("mps" if accelerator == "mps" else "cuda", "trainer.accelerator")
    if trainer["devices"] == -1 and (
        accelerator == "cpu" or (accelerator == "auto" and not _gpu())
    ):
        # Lightning's -1 is every GPU; on the CPU it raised a TypeError inside Trainer().
        raise UserError(
            f"{source}: trainer.devices -1 means every GPU, and this run is on the CPU "
            f"(trainer.accelerator {accelerator}): give a number of processes >= 1 or auto"
        )
    strategies = ["auto", *StrategyRegistry.available_strategies()]
    if trainer["strategy"] not in strategies:
        raise UserError(
            f"{source}: trainer.strategy must be auto or a Lightning strategy name "
            f"(ddp, ddp_spawn, fsdp, ...), got {trainer['strategy']!r}"
        )


def validate_config(config: dict, source: str = "config") -> dict:
    """Check every section of a resolved config; returns it. Raises UserError naming the key."""
    for section in ("model", "data", "loss", "optim", "trainer"):
        if not isinstance(config.get(section), dict):
            raise UserError(f"{source}: section {section!r} must be a mapping")
    model_config = model_config_from(config["model"], source)
    check_network_size(model_config, source)
    from glissando.losses import LossConfig

    try:
        loss = LossConfig(**config["loss"])
    except (TypeError, ValueError) as err:
        raise UserError(f"{source}: {err}") from err
    # The dense head and its term go together: a head without the term would never be
    # trained, the term without the head has nothing to score.
    if bool(model_config.nocs_head) != (loss.w_nocs > 0):
        raise UserError(
            f"{source}: model.nocs_head ({model_config.nocs_head}) and loss.w_nocs "
            f"({loss.w_nocs}) go together: set both (the head and its weight > 0) or neither"
        )
    optim = config["optim"]
    if optim["optimizer"] not in ("adam", "adamw", "sgd"):
        raise UserError(
            f"{source}: optim.optimizer must be adam, adamw or sgd, got {optim['optimizer']!r}"
        )
    # The scalar and list rules first: the checks below read lengths and orders of them.
    check_values(config, source)
    milestones, gammas = optim["milestones"], optim["gammas"]
    if len(milestones) != len(gammas):
        raise UserError(
            f"{source}: optim.milestones ({milestones}) and optim.gammas ({gammas}) must have "
            "the same length"
        )
    if list(milestones) != sorted(milestones):
        raise UserError(f"{source}: optim.milestones must be increasing, got {milestones}")
    trainer = config["trainer"]
    if trainer["max_epochs"] == -1 and trainer["max_steps"] == -1:
        raise UserError(
            f"{source}: trainer.max_epochs and trainer.max_steps are both -1 (no limit): set "
            "one of them"
        )
    check_trainer_choices(trainer, source)
    if trainer["monitor_mode"] not in ("min", "max"):
        raise UserError(f"{source}: trainer.monitor_mode must be min or max")
    if trainer["progress_bar"] not in ("auto", "tqdm", "text", "none"):
        raise UserError(f"{source}: trainer.progress_bar must be auto, tqdm, text or none")
    for key, value in (
        ("optim.fused", optim["fused"]),
        ("trainer.channels_last", trainer["channels_last"]),
    ):
        if not (value == "auto" or isinstance(value, bool)):
            raise UserError(f"{source}: {key} must be auto, true or false, got {value!r}")
    data = config["data"]
    from glissando.model.config import MAX_NUM_POINTS

    # The ground-truth points sampled per object: the model's bound (and its reason) again.
    if data["num_points"] is not None and data["num_points"] > MAX_NUM_POINTS:
        raise UserError(
            f"{source}: data.num_points must be null or at most {MAX_NUM_POINTS:,} points, "
            f"got {data['num_points']:,}"
        )
    # Names only: a null item skipped the known-split check below (null means "no validation"
    # for val_split, nothing for a training split).
    if (
        not isinstance(data["train_splits"], list)
        or not data["train_splits"]
        or not all(isinstance(split, str) for split in data["train_splits"])
    ):
        raise UserError(
            f"{source}: data.train_splits must be a non-empty list of split names, "
            f"got {data['train_splits']!r:.80}"
        )
    if data["pose_balance"] and not data["shuffle"]:
        raise UserError(
            f"{source}: data.pose_balance draws the training samples at random: it needs "
            "data.shuffle: true"
        )
    from glissando.data.options import unknown_split
    from glissando.data.registry import dataset_spec

    try:
        spec = dataset_spec(data["dataset"])
    except UserError as err:
        raise UserError(f"{source}: data.dataset: {err}") from err
    for key, splits in (("train_splits", data["train_splits"]), ("val_split", [data["val_split"]])):
        for split in splits:
            if split is not None and split not in spec.splits:
                raise UserError(
                    f"{source}: data.{key}: {unknown_split(spec.name, split, spec.splits)}"
                )
    return config


def load_config(
    path: str | Path | None = None,
    overrides: Sequence[str] | Mapping | None = None,
) -> dict:
    """Resolve a config: defaults <- YAML file (with its ``base:`` chain) <- dotted overrides."""
    config = copy.deepcopy(DEFAULT_CONFIG)
    source = "defaults"
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: config file not found")
        config = _deep_merge(config, _load_with_bases(path), "", DEFAULT_CONFIG)
        source = str(path)
    if overrides:
        tree = overrides if isinstance(overrides, Mapping) else parse_overrides(overrides)
        config = _deep_merge(config, tree, "", DEFAULT_CONFIG)
        source += " + --set"
    return validate_config(config, source)


def save_config(config: dict, path: str | Path) -> None:
    """Write a resolved config as YAML (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(config, sort_keys=False))
    os.replace(tmp, path)


#: The largest network a training config may ask for: 2e9 parameters are 8 GB of float32 weights
#: and ~32 GB with their gradients and Adam's two moments, 30x the paper's 67 M network. Sizes
#: that each pass their own field's check (2e9 categories, a pose pool of 2e9 cells) can still
#: multiply into a network no machine holds; this catches them before anything is allocated.
MAX_TRAINING_PARAMETERS = 2_000_000_000


def check_network_size(model_config, source: str = "config") -> int:
    """The parameter count of the network ``model_config`` describes, counted on the meta
    device (no memory); raises UserError naming ``source`` when it cannot be built or exceeds
    `MAX_TRAINING_PARAMETERS`."""
    from glissando.model.glissando import network_on_meta

    count = sum(p.numel() for p in network_on_meta(model_config, source).parameters())
    if count > MAX_TRAINING_PARAMETERS:
        raise UserError(
            f"{source}: the model config asks for a network of {count:,} parameters "
            f"({4 * count / 1e9:,.0f} GB of float32 weights); at most "
            f"{MAX_TRAINING_PARAMETERS:,} are trained (check model.num_categories, "
            "model.image_pose_pool, model.latent_dim and the layer widths)"
        )
    return count


def model_config_from(section: Mapping, source: str = "config"):
    """``GlissandoConfig`` from a config's ``model`` section: the preset's fields with the other
    keys over them, read by ``GlissandoConfig.from_dict`` (which refuses unknown fields, values
    of another kind than the field's and out-of-range values). Errors name ``source``."""
    from glissando.model import GlissandoConfig

    section = dict(section)
    preset = section.pop("preset", "paper")
    if preset not in MODEL_PRESETS:
        raise UserError(
            f"{source}: model.preset must be one of {', '.join(MODEL_PRESETS)}, got {preset!r}"
        )
    fields = {f.name for f in dataclasses.fields(GlissandoConfig)}
    unknown = sorted(set(section) - fields)
    if unknown:
        raise UserError(
            f"{source}: unknown model key(s) {', '.join('model.' + k for k in unknown)} "
            f"(GlissandoConfig fields: {', '.join(sorted(fields))})"
        )
    try:
        # Through from_dict, not replace: the section is read from a file like a weights
        # config.json, so it gets the same kind checks (replace took model.point_encoder: abc
        # as true, and a NaN where a width goes).
        return GlissandoConfig.from_dict(
            {**getattr(GlissandoConfig, preset)().to_dict(), **section}
        )
    except (UserError, TypeError, ValueError) as err:
        raise UserError(f"{source}: model config: {err}") from err
