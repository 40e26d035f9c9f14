"""Diagnostic probe: how fast does the demo U-Net become category-aware on the demo crops?

Usage: python tools/category_probe.py [LR] (default 3e-4); needs the demo data (runs/demo/data,
or DEMO_DATA). Trains the demo preset's U-Net encoder + a linear head on the category
(cross-entropy) for 100 steps and prints the loss and the accuracy on one validation batch.
Used to diagnose the demo's "predict the mean" plateau (docs/results.md, Demo).
"""

import os
import sys

import torch
import torch.nn as nn

from glissando.model import GlissandoNet
from glissando.train import load_config, make_data_module, model_config_from

torch.set_num_threads(1)
root = os.environ.get("DEMO_DATA", "runs/demo/data")
cfg = load_config("configs/demo.yaml", [f"data.root={root}", "data.num_workers=0"])
mc = model_config_from(cfg["model"])
dm = make_data_module(cfg, mc)
dm.setup("fit")
torch.manual_seed(0)
net = GlissandoNet(mc)
unet = net.unet
head = nn.Linear(unet(torch.zeros(1, 3, *mc.image_size)).bottleneck.shape[1], 7)
lr = float(sys.argv[1]) if len(sys.argv) > 1 else 3e-4
opt = torch.optim.Adam(list(unet.parameters()) + list(head.parameters()), lr)
val = next(iter(dm.val_dataloader()))


def logits(images):
    features = unet((images - net.image_mean) / net.image_std).bottleneck
    return head(features.mean(dim=(2, 3)))


for step, batch in enumerate(dm.train_dataloader()):
    loss = nn.functional.cross_entropy(logits(batch["image"]), batch["category_id"])
    opt.zero_grad()
    loss.backward()
    opt.step()
    if step % 20 == 0:
        with torch.no_grad():
            acc = (logits(val["image"]).argmax(1) == val["category_id"]).float().mean()
        print(step, f"loss {float(loss):.3f}", f"val acc {float(acc):.3f}", flush=True)
    if step >= 100:
        break
