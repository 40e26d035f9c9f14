"""The CPU step's speed-ups (docs/training.md, "CPU step profile") train the same thing: the
channels-last image batch, the fused Adam / AdamW kernel and the one-call gradient norm each
against its slow, obviously correct twin on random inputs of several sizes."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from glissando.errors import UserError
from glissando.losses import LossConfig
from glissando.model import GlissandoConfig
from glissando.train.config import load_config
from glissando.train.module import GlissandoLightningModule, channels_last_for, make_optimizer

NOCS_CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
NO_TRAINER_LOG = "ignore:You are trying to `self.log\\(\\)`:UserWarning"


def _batch(config: GlissandoConfig, b: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    K = torch.tensor([[1.2 * w, 0.0, (w - 1) / 2], [0.0, 1.2 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return {
        "image": torch.rand(b, 3, h, w, generator=g),
        "K_crop": K.expand(b, 3, 3).clone(),
        "points": torch.rand(b, config.num_points, 3, generator=g) - 0.5,
        "R": torch.linalg.qr(torch.randn(b, 3, 3, generator=g)).Q,
        "t": torch.stack([torch.zeros(b), torch.zeros(b), 0.5 + torch.rand(b, generator=g)], 1),
        "s": 0.15 + 0.1 * torch.rand(b, generator=g),
        "symmetric": torch.arange(b) % 2 == 0,
        "category_id": torch.arange(b) % 6 + 1,
        "category": [NOCS_CATEGORIES[k % 6] for k in range(b)],
        "handle_visible": torch.ones(b, dtype=torch.bool),
    }


def _module(channels_last) -> GlissandoLightningModule:
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(
        point_encoder=False, image_norm="batch", num_categories=6, category_input=True
    )
    loss = LossConfig(shape="chamfer", w_category=1.0)
    train = {"loss": dataclasses.asdict(loss), "trainer": {"channels_last": channels_last}}
    return GlissandoLightningModule(model=config.to_dict(), categories=[], train=train).train()


def test_channels_last_is_chosen_for_cpu_images_only():
    image = torch.zeros(2, 3, 8, 8)
    assert channels_last_for(image, "auto")
    assert channels_last_for(image, True) and not channels_last_for(image, False)
    assert not channels_last_for(torch.zeros(3, 8, 8), "auto")  # not a batch of images
    assert not channels_last_for(image.to("meta"), "auto")  # not a CPU tensor


def _step(channels_last, batch: dict, dtype: torch.dtype):
    """(loss, {name: gradient}, whether the stem saw an NHWC image) of one training step."""
    module = _module(channels_last).to(dtype)
    batch = {
        k: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v
        for k, v in batch.items()
    }
    seen = {}

    def record_layout(_module, args):
        seen["nhwc"] = args[0].is_contiguous(memory_format=torch.channels_last)

    hook = module.model.unet.stem.register_forward_pre_hook(record_layout)
    loss = module.training_step(batch, 0)
    hook.remove()
    loss.backward()
    grads = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
    return loss.detach(), grads, seen["nhwc"]


def _worst_relative_error(grads: dict, reference: dict) -> float:
    assert grads.keys() == reference.keys()
    return max(
        float((g.double() - reference[n]).norm() / reference[n].norm().clamp_min(1e-30))
        for n, g in grads.items()
    )


@pytest.mark.filterwarnings(NO_TRAINER_LOG)
@pytest.mark.parametrize("b", [2, 5])
def test_channels_last_step_matches_the_contiguous_step(b):
    # Loss and every gradient of the training step, NHWC image batch against NCHW, same weights.
    # In float64 the two must agree to rounding (the proof that the layout changes nothing). In
    # float32 this tiny BatchNorm network (its 1x1 bottleneck normalised over b values)
    # amplifies rounding to a few % of some gradients in either layout (NCHW against float64:
    # up to 0.7% at b=2; NHWC up to 2%), so there each gradient is checked to 5% of its norm,
    # which a layout mistake (channels and pixels mixed up) misses by far.
    batch = _batch(GlissandoConfig.tiny(), b, seed=b)
    fast64, fast64_grads, nhwc = _step(True, batch, torch.float64)
    slow64, slow64_grads, nchw_is_nhwc = _step(False, batch, torch.float64)
    assert nhwc and not nchw_is_nhwc
    assert not batch["image"].is_contiguous(memory_format=torch.channels_last)  # not in place
    # (The loss terms are computed in float32 whatever the model's dtype: glissando_loss.)
    torch.testing.assert_close(fast64, slow64, rtol=1e-6, atol=0.0)
    assert _worst_relative_error(fast64_grads, slow64_grads) < 1e-8
    fast32, fast32_grads, nhwc = _step(True, batch, torch.float32)
    assert nhwc
    torch.testing.assert_close(fast32, slow64, rtol=1e-5, atol=0.0)
    assert _worst_relative_error(fast32_grads, slow64_grads) < 0.05


@pytest.mark.parametrize("kind", ["adam", "adamw"])
@pytest.mark.parametrize("sizes", [[(3,)], [(4, 3, 3, 3), (7,), (5, 6)], [(64, 32), (1,)]])
def test_fused_optimizer_matches_the_per_tensor_loop(kind, sizes):
    g = torch.Generator().manual_seed(len(sizes))
    start = [torch.randn(s, generator=g) for s in sizes]
    grads = [[torch.randn(s, generator=g) for s in sizes] for _ in range(4)]
    optim = {"optimizer": kind, "lr": 1e-2, "weight_decay": 0.01}
    runs = {}
    for fused in (True, False):
        params = [torch.nn.Parameter(t.clone()) for t in start]
        optimizer = make_optimizer(params, {**optim, "fused": fused})
        assert bool(optimizer.defaults.get("fused")) == fused
        for step_grads in grads:
            for p, grad in zip(params, step_grads):
                p.grad = grad.clone()
            optimizer.step()
        runs[fused] = params
    for p, q in zip(runs[True], runs[False]):
        torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-5, atol=1e-6)


def test_auto_fuses_adam_on_cpu_and_sgd_is_never_fused():
    params = [torch.nn.Parameter(torch.zeros(3))]
    base = {"lr": 1e-3, "weight_decay": 0.0, "fused": "auto"}
    assert make_optimizer(params, {**base, "optimizer": "adam"}).defaults["fused"]
    assert not make_optimizer(params, {**base, "optimizer": "sgd"}).defaults.get("fused")


def test_fused_true_without_a_fused_kernel_names_the_option():
    # Integer tensors: no fused kernel takes them (torch itself would fail at the first step).
    params = [torch.zeros(3, dtype=torch.int64)]
    optim = {"optimizer": "adam", "lr": 1e-3, "weight_decay": 0.0, "fused": True}
    with pytest.raises(UserError, match="optim.fused=true"):
        make_optimizer(params, optim)


@pytest.mark.filterwarnings(NO_TRAINER_LOG)
def test_the_logged_gradient_norm_is_the_norm_of_every_gradient():
    module = _module("auto")
    module.training_step(_batch(module.model.config, 3, seed=0), 0).backward()
    logged = {}
    module.log = lambda name, value, **_: logged.setdefault(name, value)
    module.on_before_optimizer_step(None)
    grads = [p.grad.flatten() for p in module.parameters() if p.grad is not None]
    naive = torch.cat(grads).pow(2).sum().sqrt()
    torch.testing.assert_close(logged["train/grad_norm"], naive, rtol=1e-5, atol=0.0)


@pytest.mark.parametrize("key", ["optim.fused", "trainer.channels_last"])
@pytest.mark.parametrize("value", ["fast", "1", "null"])
def test_a_bad_switch_value_names_the_key(key, value):
    with pytest.raises(UserError, match=key.replace(".", r"\.") + " must be auto, true or false"):
        load_config(None, [f"{key}={value}"])


def test_the_switches_default_to_what_was_measured_faster():
    # Fused Adam where torch has it; channels-last off (slower backward on an AVX2 CPU).
    config = load_config(None, [])
    assert config["optim"]["fused"] == "auto" and config["trainer"]["channels_last"] is False
    assert copy.deepcopy(config) == config
