"""Argument checks shared by the point-cloud ops (precise messages naming the argument)."""

from __future__ import annotations

import numbers

import torch


def check_points(name: str, points: torch.Tensor, dim: int = 3) -> None:
    """Require a finite floating tensor of shape (B, N, dim) with N >= 1."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (B, N, {dim}), got {type(points)}")
    if points.ndim != 3 or points.shape[-1] != dim:
        raise ValueError(
            f"{name} must have shape (B, N, {dim}), got {tuple(points.shape)} (ndim={points.ndim})"
        )
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")
    if points.shape[1] < 1:
        raise ValueError(f"{name} must hold at least one point, got shape {tuple(points.shape)}")
    check_finite(name, points)


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Require all entries finite (NaN or inf in a point cloud is always a bug upstream)."""
    if not bool(torch.isfinite(tensor).all()):
        bad = int((~torch.isfinite(tensor)).sum())
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")


def check_same_batch(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same batch size, "
            f"got {a.shape[0]} and {b.shape[0]}"
        )
    if a.device != b.device:
        raise ValueError(f"{name_a} is on {a.device} but {name_b} is on {b.device}")


def check_positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_positive_float(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not (value > 0.0 and value < float("inf")):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value
