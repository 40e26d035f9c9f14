"""The dense NOCS-map head (`GlissandoConfig.nocs_head`) and its loss term (`loss.w_nocs`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from glissando.errors import UserError
from glissando.geometry import rotation_y
from glissando.losses import LossConfig, glissando_loss, nocs_map_loss, nocs_map_loss_naive
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.train.config import load_config


def tiny_config(**changes) -> GlissandoConfig:
    return GlissandoConfig.tiny().replace(
        num_categories=6, category_input=True, point_encoder=False, pose_head="image", **changes
    )


def random_maps(b: int, h: int, w: int, seed: int):
    generator = torch.Generator().manual_seed(seed)
    pred = torch.rand(b, 3, h, w, generator=generator, dtype=torch.float64) - 0.5
    target = torch.rand(b, 3, h, w, generator=generator, dtype=torch.float64) - 0.5
    mask = (torch.rand(b, h, w, generator=generator) > 0.4).double()
    return pred, target, mask


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 4, 5), (5, 8, 8)])
def test_nocs_map_loss_matches_its_loop_twin_in_value_and_gradient(shape):
    b, h, w = shape
    pred, target, mask = random_maps(b, h, w, seed=b * h)
    mask[0] = 0  # a crop without visible pixels scores 0
    axis_only = torch.arange(b) % 2 == 1
    pred.requires_grad_(True)
    fast = nocs_map_loss(pred, target, mask, axis_only)
    slow = nocs_map_loss_naive(pred, target, mask, axis_only)
    torch.testing.assert_close(fast, slow)
    assert float(fast[0].detach()) == 0.0
    (g_fast,) = torch.autograd.grad(fast.sum(), pred)
    (g_slow,) = torch.autograd.grad(slow.sum(), pred)
    torch.testing.assert_close(g_fast, g_slow)


def test_nocs_map_loss_ignores_the_spin_exactly_where_the_metric_does():
    pred, target, mask = random_maps(4, 6, 6, seed=7)
    spin = torch.from_numpy(rotation_y(1.1))
    spun = torch.einsum("ij,bjhw->bihw", spin, target)
    axis_only = torch.tensor([True, False, True, False])
    assert nocs_map_loss(target, target, mask, axis_only).abs().max() < 1e-5
    spun_loss = nocs_map_loss(spun, target, mask, axis_only)
    assert spun_loss[axis_only].abs().max() < 1e-5  # the epsilon: sqrt(1e-12)
    assert bool((spun_loss[~axis_only] > 0.05).all())
    # Off-mask pixels count for nothing.
    noisy = pred.clone()
    noisy[mask[:, None].expand_as(noisy) < 0.5] += 10.0
    torch.testing.assert_close(
        nocs_map_loss(noisy, target, mask, axis_only), nocs_map_loss(pred, target, mask, axis_only)
    )
    with pytest.raises(ValueError, match=r"mask must have shape \(4, 6, 6\)"):
        nocs_map_loss(pred, target, mask[:, :5], axis_only)


def test_the_head_starts_at_the_centre_and_feeds_the_pose_head_when_asked():
    image = torch.rand(2, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(2, 1, 1)
    category = torch.tensor([1, 4])
    plain = GlissandoNet(tiny_config()).eval()
    assert plain(image, K, category_id=category).nocs_map is None
    model = GlissandoNet(tiny_config(nocs_head=True)).eval()
    out = model(image, K, category_id=category)
    assert out.nocs_map.shape == (2, 3, 32, 32)
    assert float(out.nocs_map.detach().abs().max()) == 0.0  # zero-initialised output layer
    fed = GlissandoNet(tiny_config(nocs_head=True, nocs_to_pose=True))
    pool = fed.config.image_pose_pool
    grown = fed.pose_heads.rotation[0][0].in_features - model.pose_heads.rotation[0][0].in_features
    assert grown == 3 * pool * pool
    # The map reaches the pose head: its gradient flows from the rotation into the NOCS head.
    fed.train()
    fed(image, K, category_id=category).rotation.sum().backward()
    assert float(fed.nocs_head.out.weight.grad.abs().sum()) > 0
    with pytest.raises(UserError, match="nocs_to_pose .* needs nocs_head=True"):
        tiny_config(nocs_to_pose=True)


def test_the_term_is_weighted_into_the_loss_and_needs_its_inputs():
    b, h = 3, 8
    pred, target, mask = random_maps(b, h, h, seed=3)
    batch = {
        "points": torch.rand(b, 8, 3) - 0.5,
        "R": torch.eye(3).repeat(b, 1, 1),
        "t": torch.tensor([[0.0, 0.0, 0.6]]).repeat(b, 1),
        "s": torch.full((b,), 0.2),
        "symmetric": torch.tensor([True, False, False]),
        "category": ["bottle", "mug", "camera"],
        "handle_visible": torch.tensor([True, False, True]),
        "nocs": target.float(),
        "mask": mask.float(),
    }
    out = type(
        "Out",
        (),
        {
            "points": torch.zeros(b, 8, 3),
            "rotation": torch.eye(3).repeat(b, 1, 1),
            "translation": batch["t"].clone(),
            "scale": torch.full((b,), 0.2),
            "mu": None,
            "logvar": None,
            "category_logits": None,
            "nocs_map": pred.float(),
        },
    )()
    common = dict(shape="none", pose_form="decoupled", rotation_loss="axes", w_scale=0.0)
    terms = glissando_loss(out, batch, LossConfig(w_nocs=2.5, **common))
    # The bottle and the hidden-handle mug are compared by the axis (the metric's rule).
    axis_only = torch.tensor([True, True, False])
    expected = nocs_map_loss(pred.float(), target.float(), mask.float(), axis_only).mean()
    torch.testing.assert_close(terms["nocs"], expected)
    off = glissando_loss(out, batch, LossConfig(**common))
    assert float(off["nocs"]) == 0.0
    torch.testing.assert_close(terms["loss"] - off["loss"], 2.5 * expected)
    del batch["nocs"]
    with pytest.raises(ValueError, match="needs 'nocs' in the batch"):
        glissando_loss(out, batch, LossConfig(w_nocs=1.0, **common))
    out.nocs_map = None
    with pytest.raises(ValueError, match="set model.nocs_head"):
        glissando_loss(out, batch, LossConfig(w_nocs=1.0, **common))


def test_a_config_with_the_head_but_no_weight_or_the_reverse_is_refused():
    demo = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    with pytest.raises(UserError, match="model.nocs_head .* and loss.w_nocs .* go together"):
        load_config(demo, ["loss.w_nocs=0"])
    with pytest.raises(UserError, match="go together"):
        load_config(demo, ["model.nocs_head=false", "model.nocs_to_pose=false"])
    assert load_config(demo)["model"]["nocs_head"] is True
    plain = load_config(
        demo, ["model.nocs_head=false", "model.nocs_to_pose=false", "loss.w_nocs=0"]
    )
    assert plain["loss"]["w_nocs"] == 0


def test_a_network_with_the_head_learns_a_map_on_fixed_crops():
    """On one fixed batch the head's term falls well below its starting value: the map is
    learnable from Feature 4 (a head wired to the wrong map or a broken gradient stays put)."""
    torch.manual_seed(0)
    model = GlissandoNet(tiny_config(nocs_head=True)).train()
    b = 4
    image = torch.rand(b, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(b, 1, 1)
    category = torch.tensor([2, 3, 5, 6])
    ys, xs = np.mgrid[0:32, 0:32]
    ramp = np.stack([xs / 31 - 0.5, ys / 31 - 0.5, np.zeros_like(xs, dtype=float)])
    target = torch.from_numpy(ramp).float().repeat(b, 1, 1, 1)
    mask = torch.ones(b, 32, 32)
    axis_only = torch.zeros(b, dtype=torch.bool)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        out = model(image, K, category_id=category)
        loss = nocs_map_loss(out.nocs_map, target, mask, axis_only).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0], losses[::10]
