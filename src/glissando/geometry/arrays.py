"""Array helpers shared by the geometry modules: numpy or torch inputs, shape checks."""

from __future__ import annotations

from typing import Any

import numpy as np

# --------------------------------------------------------------------------------------------------
# helpers


def is_torch(x: Any) -> bool:
    """Whether ``x`` is a torch tensor (without importing torch for pure-numpy callers)."""
    return type(x).__module__.startswith("torch")


def swap_last(x):
    """Transpose of the last two axes (numpy or torch)."""
    return x.transpose(-1, -2) if is_torch(x) else np.swapaxes(x, -1, -2)


def as_float_array(x, name: str) -> np.ndarray:
    """``x`` as a numpy array of its floating dtype (float64 for integer input)."""
    arr = np.asarray(x)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return arr


def check_last_dims(x, dims: tuple[int, ...], name: str) -> None:
    """``ValueError`` naming ``name`` unless the trailing axes of ``x`` are ``dims``."""
    shape = tuple(x.shape)
    if len(shape) < len(dims) or shape[len(shape) - len(dims) :] != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise ValueError(f"{name} must have shape {want}, got {shape}")
