"""Adaptive average pooling written as two small matrix products, so that it exports to ONNX.

``torch.nn.AdaptiveAvgPool2d`` exports to ONNX only when the input size is a multiple of the output
size (the exporter turns it into a fixed-kernel ``AveragePool``). Glissando-Net pools maps whose
size depends on the crop size: the image pose head (``pose_head: image``) pools the U-Net
bottleneck, 2x2 for the demo's 64x64 crops, to 4x4, which the exporter refuses. Adaptive average
pooling is linear and separable: output cell ``(i, j)`` is the mean of input rows
``[floor(i H / h), ceil((i + 1) H / h))`` and columns ``[floor(j W / w), ceil((j + 1) W / w))``, so
``y = P_h x P_w^T`` with row-averaging matrices ``P_h (h, H)`` and ``P_w (w, W)``. The matrices
depend only on the (static) spatial sizes; in an exported graph they are constants and the pool is
two ``MatMul`` nodes. ``adaptive_avg_pool2d_naive`` (torch's own kernel) is the reference twin.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn


@functools.lru_cache(maxsize=64)
def _pool_matrix_array(in_size: int, out_size: int) -> np.ndarray:
    matrix = np.zeros((out_size, in_size), dtype=np.float64)
    for i in range(out_size):
        start = (i * in_size) // out_size
        end = -((-(i + 1) * in_size) // out_size)  # ceil((i + 1) * in_size / out_size)
        matrix[i, start:end] = 1.0 / (end - start)
    return matrix


def adaptive_pool_matrix(in_size: int, out_size: int) -> torch.Tensor:
    """``(out_size, in_size)`` float64 matrix whose row ``i`` averages the input cells of output
    cell ``i`` (PyTorch's adaptive pooling bins: ``[floor(i n / m), ceil((i + 1) n / m))``).

    The values are cached per size pair and every call returns a new tensor: under
    ``torch.jit.trace`` (the ONNX exporter's) a cached tensor would be recorded as its creation on
    a cold cache and as a constant on a warm one, so two traces of one module would differ."""
    if in_size < 1 or out_size < 1:
        raise ValueError(f"pool sizes must be >= 1, got in_size={in_size}, out_size={out_size}")
    return torch.from_numpy(_pool_matrix_array(in_size, out_size).copy())


def adaptive_avg_pool2d(x: torch.Tensor, output_size: tuple[int, int]) -> torch.Tensor:
    """Adaptive average pool of ``x (B, C, H, W)`` to ``(B, C, h, w)`` by two matrix products.

    Same values as ``torch.nn.functional.adaptive_avg_pool2d`` (to float rounding), for any
    ``H, W, h, w >= 1``, including upsampling (``h > H``), and exportable to ONNX for every size.
    """
    if not isinstance(x, torch.Tensor) or x.ndim != 4:
        raise ValueError(
            f"x must be a (B, C, H, W) tensor, got {getattr(x, 'shape', type(x).__name__)}"
        )
    out_h, out_w = output_size
    rows = adaptive_pool_matrix(int(x.shape[2]), int(out_h)).to(x.device, x.dtype)
    cols = adaptive_pool_matrix(int(x.shape[3]), int(out_w)).to(x.device, x.dtype)
    return torch.matmul(torch.matmul(rows, x), cols.transpose(0, 1))


def adaptive_avg_pool2d_naive(x: torch.Tensor, output_size: tuple[int, int]) -> torch.Tensor:
    """Reference twin: PyTorch's adaptive average pooling kernel."""
    return torch.nn.functional.adaptive_avg_pool2d(x, output_size)


class AdaptiveAvgPool2d(nn.Module):
    """Drop-in for ``torch.nn.AdaptiveAvgPool2d`` (no parameters, no buffers) that exports to ONNX
    for every input size: torch's kernel in eager mode and wherever the input is a multiple of
    the output (the exporter handles that case), `adaptive_avg_pool2d` while an ONNX export or a
    trace records the graph otherwise (the same values)."""

    def __init__(self, output_size: int | tuple[int, int]):
        super().__init__()
        if isinstance(output_size, int):
            output_size = (output_size, output_size)
        self.output_size = (int(output_size[0]), int(output_size[1]))
        if min(self.output_size) < 1:
            raise ValueError(f"output_size must be >= 1, got {output_size}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out_h, out_w = self.output_size
        equal_bins = x.shape[-2] % out_h == 0 and x.shape[-1] % out_w == 0
        if equal_bins or not (torch.onnx.is_in_onnx_export() or torch.jit.is_tracing()):
            # torch's kernel in eager mode (training keeps its numerics bit for bit: the matrix
            # form sums the same gradients in another order) and for equal bins, which the
            # exporter turns into a fixed AveragePool.
            return adaptive_avg_pool2d_naive(x, self.output_size)
        return adaptive_avg_pool2d(x, self.output_size)

    def extra_repr(self) -> str:
        return f"output_size={self.output_size}"
