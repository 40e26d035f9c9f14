"""Trained weights on disk without pickle: ``model.safetensors`` + ``config.json``.

A *weights folder* (``docs/internals.md``, ``docs/inference.md``) holds

- ``model.safetensors``: the ``GlissandoNet`` state dict (float tensors, no code);
- ``config.json``::

      {"format": "glissando-weights", "version": 1,
       "model": <GlissandoConfig.to_dict()>,
       "categories": ["bottle", ...],
       "normalization": {"mean": [r, g, b], "std": [r, g, b]}}

  ``normalization`` repeats the model's ``image_mean`` / ``image_std`` (the network normalises
  inside ``forward``; images are fed in [0, 1]) for readers that run the ONNX graph without
  Glissando. ``categories`` are the training categories; a detection's ``category_id`` ``k``
  (1-based, NOCS style: 0 = background) names ``categories[k - 1]``.

Loading never runs code from a file: safetensors holds raw tensors, JSON is JSON, and training
checkpoints (Lightning ``.ckpt``) are read with ``torch.load(..., weights_only=True)``. A file that
is not what it claims raises :class:`glissando.errors.UserError` naming the file.
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path
from typing import Any

from glissando.errors import UserError

WEIGHTS_FORMAT = "glissando-weights"
WEIGHTS_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
#: State-dict prefix of the network's entries in a training checkpoint (LightningModule.model).
CHECKPOINT_PREFIX = "model."

__all__ = [
    "save_pretrained",
    "load_pretrained",
    "load_training_checkpoint",
    "model_from_training_checkpoint",
    "load_model",
    "convert_checkpoint",
    "read_weights_config",
    "category_name",
]


# ------------------------------------------------------------------------------------------------
# saving


def _config_of(model) -> Any:
    config = getattr(model, "config", None)
    if config is None or not hasattr(config, "to_dict"):
        raise ValueError("model: expected a GlissandoNet (with a .config GlissandoConfig)")
    return config


def _check_categories(categories) -> list[str]:
    if categories is None:
        return []
    if isinstance(categories, str) or not all(isinstance(c, str) for c in categories):
        raise ValueError(f"categories: expected a list of category names, got {categories!r}")
    return list(categories)


def weights_config(config, categories) -> dict:
    """The ``config.json`` content for a model config and its category list."""
    return {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "model": config.to_dict(),
        "categories": _check_categories(categories),
        "normalization": {"mean": list(config.image_mean), "std": list(config.image_std)},
    }


def save_pretrained(model, folder: str | Path, categories=None) -> Path:
    """Write ``model.safetensors`` and ``config.json`` into ``folder`` (created if needed).

    Args:
        model: a ``GlissandoNet``; its ``state_dict()`` is saved on the CPU in its own dtypes.
        folder: output folder; existing files of the same names are replaced.
        categories: training category names in id order (id ``k`` = ``categories[k - 1]``).

    Returns:
        The folder, as a ``Path``.
    """
    from safetensors.torch import save_file

    config = _config_of(model)
    meta = weights_config(config, categories)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # clone(): safetensors refuses tensors sharing storage; a copy per entry is always valid.
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(folder / WEIGHTS_FILE), metadata={"format": "pt"})
    (folder / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return folder


# ------------------------------------------------------------------------------------------------
# loading


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise UserError(f"{path}: file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"{path}: cannot read ({err})") from err
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err})") from err


def _check_number_list(path: Path, name: str, value: Any, length: int) -> list[float]:
    ok = isinstance(value, list) and len(value) == length
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok or not all(math.isfinite(v) for v in value):
        raise UserError(f"{path}: {name} must be a list of {length} finite numbers, got {value!r}")
    return [float(v) for v in value]


def read_weights_config(path: str | Path) -> tuple[Any, dict]:
    """Read and validate a weights ``config.json``.

    Args:
        path: the ``config.json`` file.

    Returns:
        ``(GlissandoConfig, meta)`` where ``meta`` is the parsed JSON.

    Raises:
        UserError: naming the file, when it is not JSON, is of another format or version, or holds
            an invalid model config, category list or normalisation.
    """
    from glissando.model import GlissandoConfig

    path = Path(path)
    meta = _read_json(path)
    if not isinstance(meta, dict) or meta.get("format") != WEIGHTS_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise UserError(
            f'{path}: not a Glissando weights config (expected "format": "{WEIGHTS_FORMAT}", '
            f"found {found!r}); export a training checkpoint with "
            f"`glissando export CHECKPOINT --format safetensors --out DIR`"
        )
    version = meta.get("version")
    if isinstance(version, bool) or version != WEIGHTS_VERSION:
        raise UserError(
            f"{path}: unsupported weights version {meta.get('version')!r} "
            f"(this Glissando reads version {WEIGHTS_VERSION})"
        )
    if not isinstance(meta.get("model"), dict):
        raise UserError(f'{path}: "model" must be a GlissandoConfig dict')
    try:
        config = GlissandoConfig.from_dict(meta["model"])
    except (UserError, TypeError, ValueError) as err:
        raise UserError(f'{path}: invalid "model" config: {err}') from err
    categories = meta.get("categories", [])
    if not isinstance(categories, list) or not all(isinstance(c, str) for c in categories):
        raise UserError(f'{path}: "categories" must be a list of names, got {categories!r}')
    normalization = meta.get("normalization")
    if normalization is not None:
        if not isinstance(normalization, dict):
            raise UserError(f'{path}: "normalization" must be {{"mean": [...], "std": [...]}}')
        mean = _check_number_list(path, "normalization.mean", normalization.get("mean"), 3)
        std = _check_number_list(path, "normalization.std", normalization.get("std"), 3)
        # The network normalises with its config's values; a disagreeing file is ambiguous.
        if not (
            all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(mean, config.image_mean))
            and all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(std, config.image_std))
        ):
            raise UserError(
                f'{path}: "normalization" {normalization} disagrees with the model config\'s '
                f"image_mean {list(config.image_mean)} / image_std {list(config.image_std)}"
            )
    return config, meta


def _check_safetensors_file(path: Path) -> None:
    """Validate the safetensors framing (header length, JSON header, data extent) before loading,
    so a truncated or foreign file gets a precise message."""
    try:
        size = path.stat().st_size
        with path.open("rb") as handle:
            prefix = handle.read(8)
            if len(prefix) < 8:
                raise UserError(f"{path}: not a safetensors file (only {size} bytes)")
            (header_len,) = struct.unpack("<Q", prefix)
            if header_len == 0 or 8 + header_len > size:
                raise UserError(
                    f"{path}: not a safetensors file or truncated (header length {header_len} "
                    f"bytes, file {size} bytes)"
                )
            header_bytes = handle.read(header_len)
    except FileNotFoundError as err:
        raise UserError(f"{path}: file not found") from err
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err})") from err
    try:
        header = json.loads(header_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not a safetensors file (header is not JSON)") from err
    if not isinstance(header, dict):
        raise UserError(f"{path}: not a safetensors file (header is not a JSON object)")
    data_size = size - 8 - header_len
    end = 0
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
        if not (isinstance(offsets, list) and len(offsets) == 2):
            raise UserError(f"{path}: not a safetensors file (bad entry for tensor {name!r})")
        end = max(end, int(offsets[1]))
    if end > data_size:
        raise UserError(
            f"{path}: truncated safetensors file (tensor data needs {end} bytes, "
            f"{data_size} present)"
        )


def load_state_dict_file(path: str | Path) -> dict:
    """Read a ``.safetensors`` state dict (CPU tensors), with clear errors naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    _check_safetensors_file(path)
    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        raise UserError(f"{path}: cannot read safetensors file ({err})") from err


def _build_model(config, state: dict, source: Path):
    """The network of ``config`` with the weights ``state`` read from ``source``. The names,
    shapes and dtypes are compared on a model built on the meta device (no memory), so a config
    that asks for more than its file holds (2e9 points: a 144 GB decoder) is refused before
    anything of its size is allocated; the real model is then as large as the file's tensors."""
    import torch

    from glissando.model import GlissandoNet
    from glissando.model.glissando import network_on_meta

    expected = network_on_meta(config, source, "; the file's config is corrupt").state_dict()
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise UserError(f"{source}: the weights are not a mapping of names to tensors")
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise UserError(
            f"{source}: weights do not match the model config: "
            f"{len(missing)} missing (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    for name, tensor in state.items():
        if tuple(tensor.shape) != tuple(expected[name].shape):
            raise UserError(
                f"{source}: tensor {name!r} has shape {tuple(tensor.shape)}, the model config "
                f"expects {tuple(expected[name].shape)}"
            )
        if not tensor.dtype.is_floating_point and expected[name].dtype.is_floating_point:
            raise UserError(f"{source}: tensor {name!r} has dtype {tensor.dtype}, expected float")
    model = GlissandoNet(config)
    model.load_state_dict(state, strict=True)
    model.eval()
    return model


def _resolve_folder(folder: str | Path) -> Path:
    folder = Path(folder)
    if folder.is_file() and folder.name in (CONFIG_FILE, WEIGHTS_FILE):
        folder = folder.parent
    if not folder.exists():
        raise UserError(f"{folder}: weights folder not found")
    if not folder.is_dir():
        raise UserError(
            f"{folder}: expected a weights folder with {WEIGHTS_FILE} and {CONFIG_FILE}"
        )
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not (folder / name).is_file():
            raise UserError(f"{folder}: missing {name} (a weights folder holds both files)")
    return folder


def load_pretrained(folder: str | Path) -> tuple[Any, dict]:
    """Load a weights folder written by :func:`save_pretrained` (or ``glissando export``).

    Args:
        folder: the folder (or its ``config.json`` / ``model.safetensors``).

    Returns:
        ``(model, meta)``: a ``GlissandoNet`` in eval mode on the CPU, and the parsed
        ``config.json`` (keys ``format``, ``version``, ``model``, ``categories``,
        ``normalization``).
    """
    folder = _resolve_folder(folder)
    config, meta = read_weights_config(folder / CONFIG_FILE)
    state = load_state_dict_file(folder / WEIGHTS_FILE)
    model = _build_model(config, state, folder / WEIGHTS_FILE)
    return model, meta


#: File signatures of what is often passed where a checkpoint is expected, for the message.
_OTHER_FORMATS = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF8", "a GIF image"),
    (b"\x1f\x8b", "a gzip archive"),
    (b"\x93NUMPY", "a NumPy .npy array"),
)


def describe_file(path: Path, head: bytes) -> str:
    """What a file that is not a PyTorch checkpoint looks like, from its first bytes (for
    messages): an image, an ONNX model, a safetensors file, text, or unknown bytes."""
    for signature, name in _OTHER_FORMATS:
        if head.startswith(signature):
            return name
    if len(head) >= 10 and head[8:10] == b'{"' and struct.unpack("<Q", head[:8])[0] < 1 << 30:
        return f"a safetensors file (a weights folder holds it beside its {CONFIG_FILE})"
    # ONNX ModelProto: field 1 (ir_version) first, then the producer's name.
    if head[:1] == b"\x08" and (path.suffix == ".onnx" or b"pytorch" in head[:64]):
        return "an ONNX model (glissando predict runs it; this needs a training checkpoint)"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return f"not a known format (it starts with the bytes {head[:8].hex(' ')})"
    if text.lstrip().startswith(("{", "[")):
        return "a JSON text file"
    return "a text file"


def _pickle_globals(data: bytes) -> list[str]:
    """The ``module.name`` globals a pickle references, read from its opcodes without running
    anything (``pickletools``); empty when it references none or is not a readable pickle."""
    import pickletools

    names: list[str] = []
    strings: list[str] = []
    try:
        for opcode, arg, _ in pickletools.genops(data):
            if isinstance(arg, str):
                strings.append(arg)
            if opcode.name in ("GLOBAL", "INST"):
                names.append(str(arg).replace(" ", "."))
            elif opcode.name == "STACK_GLOBAL" and len(strings) >= 2:
                names.append(f"{strings[-2]}.{strings[-1]}")
    except Exception:  # noqa: BLE001 - a corrupt pickle: whatever was read so far
        pass
    return names


def read_torch_checkpoint(path: str | Path) -> Any:
    """``torch.load(path, weights_only=True)`` with every failure a `UserError` naming the file
    and saying what it is: missing, a folder, empty, another kind of file (an image, an ONNX
    model, text: told from its first bytes, never handed to the unpickler), truncated or corrupt,
    or a pickle that references code (the global is named; nothing is run)."""
    path = Path(path)
    import pickle

    import torch

    if path.is_dir():
        raise UserError(
            f"{path}: is a folder, not a checkpoint file (a weights folder is read by "
            "glissando predict / export; evaluate takes the training .ckpt)"
        )
    try:
        with path.open("rb") as handle:
            head = handle.read(64)
    except FileNotFoundError as err:
        raise UserError(f"{path}: file not found") from err
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err.strerror or err})") from err
    expected = "a PyTorch checkpoint (.ckpt, written by glissando train) was expected"
    if not head:
        raise UserError(f"{path}: not a readable PyTorch checkpoint: the file is empty; {expected}")
    # torch.save writes a zip archive; older PyTorch versions a pickle (protocol 2, 0x80 0x02).
    if not (head.startswith(b"PK\x03\x04") or head.startswith(b"\x80")):
        raise UserError(
            f"{path}: not a PyTorch checkpoint: it is {describe_file(path, head)}; {expected}"
        )
    try:
        return torch.load(str(path), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as err:
        text = str(err)
        unsupported = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
        names = [unsupported.group(1)] if unsupported else []
        if not names and head.startswith(b"\x80"):
            names = _pickle_globals(path.read_bytes())
        if names:
            raise UserError(
                f"{path}: refused to load: the checkpoint's pickle references "
                f"{', '.join(sorted(set(names))[:3])}, beyond plain tensors and Python types "
                "(torch.load weights_only=True rejected it); Glissando never unpickles "
                "arbitrary objects"
            ) from err
        match = re.search(r"WeightsUnpickler error:\s*(.+)", text)
        reason = match.group(1).strip() if match else text.strip().splitlines()[-1]
        raise UserError(
            f"{path}: not a readable PyTorch checkpoint (corrupt or truncated: {reason})"
        ) from err
    except Exception as err:  # a foreign file breaks the unpickler in many ways (KeyError, ...)
        raise UserError(
            f"{path}: not a readable PyTorch checkpoint ({type(err).__name__}: {err})"
        ) from err


def load_training_checkpoint(path: str | Path) -> tuple[Any, dict]:
    """Load the network of a Lightning training checkpoint (``docs/internals.md``).

    Args:
        path: a ``.ckpt`` written by ``glissando train``: ``hyper_parameters`` holds
            ``{"model": GlissandoConfig dict, "categories": [...], ...}`` and the network's weights
            are the ``state_dict`` entries prefixed ``model.``.

    Returns:
        ``(model, meta)`` with ``meta`` in the ``config.json`` layout of :func:`save_pretrained`
        (so a converted folder and the checkpoint describe the model identically), plus
        ``meta["train"]``: the resolved training config the checkpoint holds (``{}`` if none),
        from which evaluation takes the data settings.

    This is the project's one checkpoint loader (evaluation, the tools, the Predictor): every
    tensor is checked against the model config's names, shapes and dtypes.
    """
    path = Path(path)
    return model_from_training_checkpoint(read_torch_checkpoint(path), path)


def model_from_training_checkpoint(checkpoint: Any, path: str | Path) -> tuple[Any, dict]:
    """`load_training_checkpoint` on a checkpoint already read (`read_torch_checkpoint`) from
    ``path`` (named in the errors)."""
    from glissando.model import GlissandoConfig

    path = Path(path)
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise UserError(f"{path}: not a Glissando training checkpoint (no 'state_dict')")
    hparams = checkpoint.get("hyper_parameters")
    if not isinstance(hparams, dict) or not isinstance(hparams.get("model"), dict):
        raise UserError(
            f"{path}: not a Glissando training checkpoint (hyper_parameters['model'] missing)"
        )
    try:
        config = GlissandoConfig.from_dict(hparams["model"])
    except (UserError, TypeError, ValueError) as err:
        raise UserError(f"{path}: invalid model config in hyper_parameters: {err}") from err
    state = {
        key[len(CHECKPOINT_PREFIX) :]: value
        for key, value in checkpoint["state_dict"].items()
        if isinstance(key, str) and key.startswith(CHECKPOINT_PREFIX)
    }
    if not state:
        raise UserError(f"{path}: no '{CHECKPOINT_PREFIX}*' weights in the state_dict")
    categories = hparams.get("categories") or []
    try:
        meta = weights_config(config, categories)
    except ValueError as err:
        raise UserError(f"{path}: hyper_parameters['categories']: {err}") from err
    model = _build_model(config, state, path)
    train = hparams.get("train") or {}
    if not isinstance(train, dict):
        raise UserError(f"{path}: hyper_parameters['train'] is not a config mapping")
    return model, {**meta, "train": train}


def load_model(path: str | Path) -> tuple[Any, dict]:
    """Load a model from a weights folder or a training checkpoint (chosen by what ``path`` is).

    Returns ``(GlissandoNet in eval mode, meta)`` as :func:`load_pretrained`.
    """
    path = Path(path)
    if path.is_dir() or path.name in (CONFIG_FILE, WEIGHTS_FILE):
        return load_pretrained(path)
    if not path.exists():
        raise UserError(f"{path}: model not found (expected a weights folder or a .ckpt file)")
    if path.suffix == ".safetensors":
        raise UserError(
            f"{path}: a bare .safetensors file has no model config; pass the folder that "
            f"holds it and its {CONFIG_FILE}"
        )
    return load_training_checkpoint(path)


def convert_checkpoint(checkpoint: str | Path, folder: str | Path) -> Path:
    """Convert a training checkpoint into a weights folder (``glissando export --format
    safetensors``). Returns the folder."""
    model, meta = load_training_checkpoint(checkpoint)
    return save_pretrained(model, folder, meta["categories"])


def category_name(categories: list[str], category_id: int | None) -> str | None:
    """Name of a 1-based category id (0 / None / out of range: None)."""
    if category_id is None or not 1 <= int(category_id) <= len(categories):
        return None
    return categories[int(category_id) - 1]
