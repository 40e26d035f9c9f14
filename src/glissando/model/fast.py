"""`fast_inference(model)`: an inference-only wrapper of `GlissandoNet` (docs/model.md, "Fast
inference"): the same outputs to 1e-5, run as a frozen TorchScript trace where it can be."""

from __future__ import annotations

import copy

import torch
from torch import nn

from glissando.model.config import GlissandoConfig
from glissando.model.glissando import GlissandoNet, GlissandoOutput


class _OutputTuple(nn.Module):
    """``GlissandoNet`` at inference returning its non-None outputs as a tuple (what
    `torch.jit.trace` can record); ``present`` says which `GlissandoOutput` fields they are."""

    def __init__(self, model: GlissandoNet, present: tuple[bool, ...]):
        super().__init__()
        self.model = model
        self.present = present

    def forward(self, image: torch.Tensor, K_crop: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(image, K_crop)
        return tuple(v for v, keep in zip(out, self.present) if keep)


class FastGlissandoNet(nn.Module):
    """Inference-only wrapper made by `fast_inference`: ``forward(image, K_crop)`` under
    `torch.inference_mode`, same `GlissandoOutput` as the model (to 1e-5).

    With ``frozen`` (and a model that takes no category input) the first call traces the
    network (`torch.jit.trace`) and freezes the trace (`torch.jit.freeze`: weights become
    constants); later calls run the frozen graph, for every batch size, on the device and dtype
    it was traced for (another device or dtype traces again). The frozen graph runs the same
    kernels without the Python interpreter between the ~1,000 operators of a frame, which at
    batch 1 on a CPU saves ~10% (docs/results.md). Input shapes are checked as by the model.
    """

    def __init__(self, model: GlissandoNet, channels_last: bool, frozen: bool = True):
        super().__init__()
        self.model = model
        self.channels_last = channels_last
        self.frozen = frozen and not model.config.category_input
        self._graphs: dict[tuple, tuple[torch.jit.ScriptModule, tuple[bool, ...]]] = {}

    @property
    def config(self) -> GlissandoConfig:
        return self.model.config

    @property
    def point_encoder(self) -> None:
        return None

    def forward(
        self, image: torch.Tensor, K_crop: torch.Tensor, category_id: torch.Tensor | None = None
    ) -> GlissandoOutput:
        with torch.inference_mode():
            if self.channels_last:
                image = image.contiguous(memory_format=torch.channels_last)
            if not self.frozen:
                return self.model(image, K_crop, category_id=category_id)
            self.model._check_inputs(image, K_crop)
            key = (image.device, image.dtype, K_crop.dtype)
            if key not in self._graphs:
                out = self.model(image, K_crop)
                self._graphs[key] = self._freeze(image, K_crop, out)
                return out
            graph, present = self._graphs[key]
            values = iter(graph(image, K_crop))
            return GlissandoOutput(*(next(values) if keep else None for keep in present))

    def _freeze(self, image, K_crop, out: GlissandoOutput):
        import warnings

        present = tuple(v is not None for v in out)
        # Traced outside inference mode (a trace records autograd-free ops but needs ordinary
        # tensors); the shape checks of forward() are constant for the traced crop size.
        # TorchScript is deprecated in favour of torch.compile / torch.export, which run slower
        # here (docs/results.md): the choice is documented, so its warnings are not repeated.
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", message=".*torch.jit.* is deprecated.*")
            example = (image.clone(), K_crop.clone())
            traced = torch.jit.trace(_OutputTuple(self.model, present), example, check_trace=False)
            return torch.jit.freeze(traced.eval()), present


def fast_inference(
    model: GlissandoNet, channels_last: bool = True, frozen: bool = True
) -> FastGlissandoNet:
    """An inference-only copy of ``model`` (the model itself is not changed): the point encoder is
    dropped, parameters are frozen, conv weights and activations use ``channels_last`` (oneDNN's
    preferred layout on CPU), ``forward`` runs under `torch.inference_mode` (no autograd
    bookkeeping) and, with ``frozen`` (models without ``category_input``), as a frozen
    TorchScript trace (see `FastGlissandoNet`). Outputs equal the model's eval-mode outputs to
    1e-5 (tested).

    `torch.compile` was measured and is not used: on this CPU build it compiles (~80 s) but runs
    slower than eager (docs/model.md); `torch.jit.optimize_for_inference` on the frozen trace was
    slower than the frozen trace alone (docs/results.md)."""
    fast = copy.deepcopy(model).eval()
    fast.point_encoder = None
    fast.requires_grad_(False)
    if channels_last:
        fast = fast.to(memory_format=torch.channels_last)
    return FastGlissandoNet(fast, channels_last, frozen)
