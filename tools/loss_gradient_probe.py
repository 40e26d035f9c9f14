"""Diagnostic probe: how strongly does each weighted loss term pull on a part of the network?

Usage: python tools/loss_gradient_probe.py [CHECKPOINT|-] [PREFIX] [KEY=VALUE ...]
(defaults: ``-`` = a freshly initialised network, PREFIX ``unet.encoder``). Builds the model of
``configs/demo.yaml`` with the given ``--set``-style overrides (or loads CHECKPOINT's weights
into it), takes one training batch of ``data.root`` and prints, for every term of the loss
(shape, KL, pose, scale, category, rotation), its weighted value and the norm of its gradient
with respect to the parameters whose names start with PREFIX. Used to find which term drives the
image encoder of the demo (docs/results.md, Demo): e.g. ``python tools/loss_gradient_probe.py -
unet.encoder model.point_encoder=true model.image_norm=batch model.num_categories=6
loss.w_category=1``.
"""

import sys

import torch

from glissando import losses
from glissando.model import GlissandoNet
from glissando.train.config import load_config, model_config_from
from glissando.train.data import GlissandoDataModule
from glissando.train.module import training_forward


def main() -> None:
    checkpoint = sys.argv[1] if len(sys.argv) > 1 else "-"
    prefix = sys.argv[2] if len(sys.argv) > 2 else "unet.encoder"
    overrides = ["data.num_workers=0", *sys.argv[3:]]
    config = load_config("configs/demo.yaml", overrides)
    torch.manual_seed(0)
    model_config = model_config_from(config["model"])
    data = GlissandoDataModule(config, model_config)
    data.setup("fit")
    batch = next(iter(data.train_dataloader()))
    model = GlissandoNet(model_config)
    if checkpoint != "-":
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]
        model.load_state_dict({k[len("model.") :]: v for k, v in state.items()})
    loss_config = losses.LossConfig(**config["loss"])
    output = training_forward(model, batch)
    terms = losses.glissando_loss(output, batch, loss_config)
    weights = {
        "shape": loss_config.w_shape,
        "kld": loss_config.w_kld,
        "pose": loss_config.w_pose,
        "scale": loss_config.w_scale,
        "category": loss_config.w_category,
        "rotation": loss_config.w_rotation,
    }
    params = [p for name, p in model.named_parameters() if name.startswith(prefix)]
    if not params:
        raise SystemExit(f"no parameters start with {prefix!r}")
    print(f"{len(params)} parameter tensors under {prefix!r}; checkpoint {checkpoint}")
    for name, weight in weights.items():
        term = weight * terms[name]
        if not term.requires_grad:
            print(f"{name:9s} weighted {float(term):9.4f}  (no gradient)")
            continue
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
        norm = torch.sqrt(sum((g**2).sum() for g in grads if g is not None))
        print(f"{name:9s} weighted {float(term.detach()):9.4f}  gradient norm {float(norm):.4f}")


if __name__ == "__main__":
    main()
