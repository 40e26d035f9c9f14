"""Tests of `glissando.model`: config, shapes, gradients, ablations, feature transforms, pose
parameterisation, parameter count and the fast inference path.

Most tests use `GlissandoConfig.tiny()`; the paper network is built on the meta device for its
parameter count and run once at batch 1.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from glissando.errors import UserError
from glissando.model import (
    GlissandoConfig,
    GlissandoNet,
    GlissandoOutput,
    decode_translation,
    encode_translation,
    fast_inference,
    format_parameter_breakdown,
    parameter_breakdown,
)
from glissando.model.heads import normalize_quaternion
from glissando.model.transform import DECODER_LAYER_TO_FEATURE, ENCODER_LEVEL_TO_DECODER_GROUP
from glissando.model.unet import num_groups

ABLATIONS = {
    "default": {},
    "latent8": {"latent_dim": 8},
    "pose_image": {"pose_head": "image"},
    "pose_none": {"pose_head": "none"},
    "pose_joint": {"pose_head": "joint"},
    "disen": {"encoder_transform": False},
    "disde": {"decoder_transform": False},
    "star": {"point_encoder": False},
    "no_scale": {"scale_head": False},
}


def random_quaternion(b: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(b, 4, generator=generator)
    return q / q.norm(dim=-1, keepdim=True)


def make_batch(config: GlissandoConfig, b: int = 2, seed: int = 0) -> dict:
    """Random crops with a plausible camera and a pose that projects inside the crop."""
    from glissando.geometry import quaternion_to_matrix

    g = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    f = 1.2 * w
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    K = K.expand(b, 3, 3).clone()
    K[:, 0, 2] += torch.randn(b, generator=g)
    depth = 0.5 + 0.3 * torch.rand(b, generator=g)
    translation = torch.stack(
        [0.02 * torch.randn(b, generator=g), 0.02 * torch.randn(b, generator=g), depth], dim=-1
    )
    return {
        "image": torch.rand(b, 3, h, w, generator=g),
        "K_crop": K,
        "points": torch.rand(b, config.num_points, 3, generator=g) - 0.5,
        "rotation": quaternion_to_matrix(random_quaternion(b, g)),
        "translation": translation,
        "scale": 0.15 + 0.1 * torch.rand(b, generator=g),
    }


def output_loss(out: GlissandoOutput, seed: int = 1) -> torch.Tensor:
    """A loss using every output, with random weights so that no gradient cancels by symmetry."""
    g = torch.Generator().manual_seed(seed)
    total = out.points.new_zeros(())
    for value in out:
        if value is not None:
            total = total + (value * torch.randn(value.shape, generator=g)).sum()
    return total


@pytest.fixture(scope="module")
def tiny() -> GlissandoConfig:
    return GlissandoConfig.tiny()


# ------------------------------------------------------------------------------------------------
# config


@pytest.mark.parametrize("preset", ["paper", "pix3d", "demo", "tiny"])
def test_config_json_round_trip(preset, tmp_path):
    config = getattr(GlissandoConfig, preset)()
    path = tmp_path / "config.json"
    path.write_text(config.to_json())
    again = GlissandoConfig.from_json(path.read_text())
    assert again == config
    assert GlissandoConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    # Plain JSON types only.
    assert json.loads(config.to_json()) == config.to_dict()


def test_config_saved_before_the_roi_levels_field_keeps_its_architecture():
    """A config dict saved before `encoder_transform_levels` existed (checkpoints, weights) has
    ``roi_box_size: None, roi_sampling_ratio: 1`` and no levels key: it loads as the legacy
    four-level single-sample transform, so its state dict still fits."""
    saved = GlissandoConfig.tiny().legacy_roi().to_dict()
    del saved["encoder_transform_levels"]
    loaded = GlissandoConfig.from_dict(saved)
    assert loaded == GlissandoConfig.tiny().legacy_roi()
    assert loaded.encoder_transform_levels == 4 and loaded.roi_box_sizes() == (1.0, 2.0, 4.0, 8.0)
    with pytest.raises(UserError, match="roi_box_size must be None or 5"):
        GlissandoConfig.tiny().replace(roi_box_size=(2.0, 4.0, 8.0, 16.0))
    with pytest.raises(UserError, match="encoder_transform_levels must be 4"):
        GlissandoConfig.tiny().replace(encoder_transform_levels=3)


def test_config_paper_matches_the_paper():
    c = GlissandoConfig.paper()
    assert c.image_size == (128, 128) and c.num_points == 2048 and c.latent_dim == 256
    assert c.decoder_fc == (256, 512, 1024, 2048, 4096)
    assert len(c.sa_npoints) == 5 and len(c.pose_hidden) + 1 == 5
    assert c.pose_head == "decoder" and c.point_encoder and c.encoder_transform
    assert c.decoder_transform
    pix3d = GlissandoConfig.pix3d()
    assert pix3d.image_size == (192, 256) and pix3d.num_points == 10_000


def test_config_unknown_key_and_bad_values_raise_clear_errors():
    data = GlissandoConfig.tiny().to_dict()
    data["latent_size"] = 3
    with pytest.raises(UserError, match="latent_size"):
        GlissandoConfig.from_dict(data)
    with pytest.raises(UserError, match="not valid JSON"):
        GlissandoConfig.from_json("{nope")
    with pytest.raises(UserError, match="image_size"):
        GlissandoConfig(image_size=(100, 128))
    with pytest.raises(UserError, match="pose_head"):
        GlissandoConfig(pose_head="after_encoder")
    with pytest.raises(UserError, match="sa_radii"):
        GlissandoConfig(sa_radii=(0.1, 0.2))
    with pytest.raises(UserError, match="sa_npoints"):
        GlissandoConfig(num_points=512)  # SA level 1 asks for 1024 of 512 points
    with pytest.raises(UserError, match="no field"):
        GlissandoConfig.tiny().replace(latent=3)


def test_config_image_size_int_and_hierarchy_spec():
    c = GlissandoConfig.tiny().replace(image_size=64)
    assert c.image_size == (64, 64)
    spec = c.hierarchy_spec()
    assert spec == {
        "npoints": list(c.sa_npoints),
        "radii": list(c.sa_radii),
        "nsamples": list(c.sa_nsamples),
    }


def test_group_norm_groups_rule():
    assert num_groups(4096) == 32
    assert num_groups(16) == 4
    assert num_groups(24) == 6
    assert num_groups(3) == 1
    assert num_groups(96) == 24
    assert num_groups(6, min_group_channels=2) == 3


def test_norm_layer_is_injectable(tiny):
    """A custom ``norm_layer`` factory replaces every normalisation layer of the model."""
    made = []

    def layer_norm_like(channels: int) -> torch.nn.Module:
        made.append(channels)
        return torch.nn.GroupNorm(1, channels)

    model = GlissandoNet(tiny, norm_layer=layer_norm_like)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert len(norms) == len(made) > 0
    assert all(m.num_groups == 1 for m in norms)
    default = GlissandoNet(tiny)
    assert len([m for m in default.modules() if isinstance(m, torch.nn.GroupNorm)]) == len(made)
    batch = make_batch(tiny)
    assert model(**batch).points.shape == (2, tiny.num_points, 3)


# ------------------------------------------------------------------------------------------------
# shapes, dtypes, gradients


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_shapes_dtypes_and_gradients_for_every_ablation(name, tiny):
    config = tiny.replace(**ABLATIONS[name])
    torch.manual_seed(0)
    model = GlissandoNet(config).train()
    batch = make_batch(config, b=2)
    out = model(**batch)
    b, n = 2, config.num_points
    assert out.points.shape == (b, n, 3)
    assert out.quaternion.shape == (b, 4) and out.rotation.shape == (b, 3, 3)
    assert out.translation.shape == (b, 3) and out.scale.shape == (b,)
    for value in out:
        if value is not None:
            assert value.dtype == torch.float32
            assert torch.isfinite(value).all()
    torch.testing.assert_close(out.quaternion.norm(dim=-1), torch.ones(b))
    assert (out.quaternion[:, 3] >= 0).all()
    if config.point_encoder:
        assert out.mu.shape == (b, config.latent_dim) and out.logvar.shape == (b, config.latent_dim)
    else:
        assert out.mu is None and out.logvar is None
        assert model.point_encoder is None
    output_loss(out).backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None, f"{name}: no gradient reaches {pname}"
        assert torch.isfinite(p.grad).all(), pname
        # Glissando-Net*: z = 0 always, so the first decoder layer sees zeros and outputs
        # ReLU(norm bias) = ReLU(0): none of its parameters gets a gradient (docs/model.md).
        dead = not config.point_encoder and pname.startswith("point_decoder.layers.0.")
        assert (p.grad.abs().sum() > 0) != dead, f"{name}: gradient at {pname} wrong"

    # Inference: same shapes, z = 0, no gradient into the point encoder.
    model.zero_grad(set_to_none=True)
    inf = model(batch["image"], batch["K_crop"])
    assert inf.mu is None and inf.logvar is None
    assert inf.points.shape == (b, n, 3)
    output_loss(inf).backward()
    # DisDe at inference: with z = 0 and no decoder-side vectors, nothing downstream sees the image
    # unless the pose head reads the bottleneck (the paper's DisDe collapse), so the U-Net is idle.
    image_unused = not config.decoder_transform and config.pose_head != "image"
    for pname, p in model.named_parameters():
        if pname.startswith("point_encoder.") or (image_unused and pname.startswith("unet.")):
            assert p.grad is None, pname
        else:
            assert p.grad is not None, pname


def test_demo_preset_trains_and_infers_with_the_right_shapes():
    config = GlissandoConfig.demo()
    torch.manual_seed(0)
    model = GlissandoNet(config).train()
    batch = make_batch(config, b=2)
    out = model(**batch)
    assert out.points.shape == (2, 512, 3) and out.mu.shape == (2, config.latent_dim)
    output_loss(out).backward()
    assert all(p.grad is not None for p in model.parameters())
    model.eval()
    with torch.no_grad():
        inf = model(batch["image"], batch["K_crop"])
    assert inf.points.shape == (2, 512, 3) and inf.mu is None
    n = sum(p.numel() for p in model.parameters())
    assert 1e6 < n < 10e6  # narrow enough for a 2-core CPU


def test_pix3d_preset_shapes_on_meta_device():
    with torch.device("meta"):
        model = GlissandoNet(GlissandoConfig.pix3d())
        image = torch.empty(1, 3, 192, 256)
        assert model.point_decoder.to_points.out_features == 30_000
        feats = model.unet(image)
    assert feats.bottleneck.shape == (1, 512, 6, 8)
    assert [tuple(f.shape[-2:]) for f in feats.features] == [
        (24, 32),
        (48, 64),
        (96, 128),
        (192, 256),
    ]


def test_non_square_image_and_many_points():
    config = GlissandoConfig.tiny().replace(image_size=(32, 64), num_points=10_000)
    model = GlissandoNet(config).train()
    batch = make_batch(config, b=1)
    out = model(**batch)
    assert out.points.shape == (1, 10_000, 3)
    assert out.mu.shape == (1, config.latent_dim)


def test_bad_inputs_raise_clear_errors(tiny):
    model = GlissandoNet(tiny)
    batch = make_batch(tiny)
    with pytest.raises(ValueError, match="image must be"):
        model(batch["image"][:, :, :16], batch["K_crop"])
    with pytest.raises(ValueError, match="K_crop"):
        model(batch["image"], batch["K_crop"][:1])
    with pytest.raises(ValueError, match="missing"):
        model(batch["image"], batch["K_crop"], points=batch["points"])
    with pytest.raises(ValueError, match="hierarchy"):
        model(**batch, hierarchy={"fps": [torch.zeros(2, 3, dtype=torch.long)] * 5, "group": []})


def test_input_normalisation_is_a_configurable_buffer(tiny):
    torch.manual_seed(0)
    model = GlissandoNet(tiny).eval()
    assert "image_mean" in model.state_dict() and "image_std" in model.state_dict()
    other = GlissandoNet(tiny.replace(image_mean=(0.0, 0.0, 0.0), image_std=(1.0, 1.0, 1.0)))
    other.load_state_dict(
        {k: v for k, v in model.state_dict().items() if "image_" not in k}, strict=False
    )
    other.eval()
    batch = make_batch(tiny)
    a = model(batch["image"], batch["K_crop"]).points
    b = other(batch["image"], batch["K_crop"]).points
    c = other((batch["image"] - model.image_mean) / model.image_std, batch["K_crop"]).points
    assert not torch.allclose(a, b)
    torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# encoder path


def test_inference_never_touches_the_encoder(tiny):
    torch.manual_seed(0)
    model = GlissandoNet(tiny).eval()
    batch = make_batch(tiny)

    def fail(*_args):
        raise AssertionError("the point encoder ran at inference")

    handle = model.point_encoder.register_forward_pre_hook(fail)
    with torch.no_grad():
        full = model(batch["image"], batch["K_crop"])
    handle.remove()
    stripped = model.without_encoder()
    assert stripped.point_encoder is None
    assert not any(k.startswith("point_encoder.") for k in stripped.state_dict())
    with torch.no_grad():
        cut = stripped(batch["image"], batch["K_crop"])
        # The stripped model also ignores training inputs (z = 0, like Glissando-Net*).
        cut_with_points = stripped(**batch)
    # Deleting the submodule outright works too.
    deleted = stripped.without_encoder()
    del deleted.point_encoder
    with torch.no_grad():
        cut_deleted = deleted(batch["image"], batch["K_crop"])
    for a, b, c, d in zip(full, cut, cut_with_points, cut_deleted):
        if a is None:
            assert b is None and c is None and d is None
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=0)
            torch.testing.assert_close(a, c, rtol=0, atol=0)
            torch.testing.assert_close(a, d, rtol=0, atol=0)


def test_eval_mode_with_points_uses_mu_and_training_mode_samples(tiny):
    torch.manual_seed(0)
    model = GlissandoNet(tiny)
    batch = make_batch(tiny)
    model.eval()
    a = model(**batch)
    b = model(**batch)
    torch.testing.assert_close(a.points, b.points, rtol=0, atol=0)
    # z = mu: feeding mu as the code through the decoder gives the same points.
    model.train()
    torch.manual_seed(1)
    c = model(**batch)
    torch.manual_seed(2)
    d = model(**batch)
    torch.testing.assert_close(c.mu, d.mu)
    assert not torch.allclose(c.points, d.points)  # reparameterisation noise differs


def test_given_hierarchy_equals_computed_hierarchy(tiny, monkeypatch):
    """The loader's hierarchy (numpy, per sample, then stacked) and the model's own (torch; also
    with the GPU-path torch twins forced) give identical encodings."""
    import glissando.ops.hierarchy as hierarchy_module
    from glissando.ops import ball_query_torch, build_point_hierarchy, farthest_point_sample_torch

    torch.manual_seed(0)
    model = GlissandoNet(tiny).eval()
    batch = make_batch(tiny, b=3, seed=5)
    per_sample = [
        build_point_hierarchy(p.numpy().astype(np.float32), **tiny.hierarchy_spec())
        for p in batch["points"]
    ]
    stacked = {
        key: [np.stack([h[key][i] for h in per_sample]) for i in range(len(tiny.sa_npoints))]
        for key in ("fps", "group")
    }
    computed = model(**batch)
    given = model(**batch, hierarchy=stacked)
    torch.testing.assert_close(given.mu, computed.mu, rtol=0, atol=0)
    torch.testing.assert_close(given.points, computed.points, rtol=0, atol=0)
    with monkeypatch.context() as m:
        m.setattr(hierarchy_module, "farthest_point_sample", farthest_point_sample_torch)
        m.setattr(hierarchy_module, "ball_query", ball_query_torch)
        twins = model(**batch)
    torch.testing.assert_close(twins.mu, computed.mu, rtol=0, atol=0)
    # A different (shuffled) hierarchy changes the encoding: the hierarchy is really used.
    shuffled = {k: [np.array(a) for a in v] for k, v in stacked.items()}
    shuffled["fps"][0] = shuffled["fps"][0][:, ::-1].copy()
    assert not torch.allclose(model(**batch, hierarchy=shuffled).mu, computed.mu)


# ------------------------------------------------------------------------------------------------
# feature transforms


def _decoder_maps(config, h, w):
    """Zero maps shaped as `UNetOutput.decoder_outputs` (decoder groups 1..5, coarse to fine)."""
    c = config.unet_base_channels
    strides = [2 ** (4 - g) for g in range(5)]
    return [torch.zeros(1, c * st, h // st, w // st) for st in strides]


@pytest.mark.parametrize("levels", [4, 5])
def test_encoder_side_transform_samples_the_projected_pixel(tiny, levels):
    """Single-sample RoI (the legacy transform, a one-cell box at ratio 1): a map with one hot
    cell gives exactly the hot value at a point projecting onto that cell's centre; moving the
    pose by one cell moves the sample off it. With 5 levels, SA level 5 samples stride 16."""
    config = tiny.legacy_roi()
    if levels == 5:
        config = config.replace(encoder_transform_levels=5)
    h, w = (64, 64) if levels == 5 else tiny.image_size  # a stride-16 map needs room for 5 cells
    model = GlissandoNet(config.replace(image_size=(h, w)))
    f = 50.0
    K = torch.tensor([[[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]])
    R = torch.eye(3)[None]
    s = torch.tensor([0.2])
    depth = 0.5
    assert config.encoder_level_strides() == (1, 2, 4, 8, 16)[:levels]
    for level in range(levels):
        stride = config.encoder_level_strides()[level]
        channels = config.encoder_level_channels()[level]
        features = _decoder_maps(config, h, w)
        j = ENCODER_LEVEL_TO_DECODER_GROUP[level]
        assert features[j].shape[1] == channels and features[j].shape[-1] == w // stride
        row, col = (h // stride) // 2 - 1, (w // stride) // 2  # away from the border
        hot = torch.arange(1.0, channels + 1.0)
        features[j][0, :, row, col] = hot
        # The cell's centre in crop pixels (pixel centres at integers).
        u, v = (col + 0.5) * stride - 0.5, (row + 0.5) * stride - 0.5
        centre_cam = torch.tensor(
            [(u - K[0, 0, 2]) / f * depth, (v - K[0, 1, 2]) / f * depth, depth]
        )
        t = centre_cam[None]
        # A second point at the centre of a cell two cells away in both directions (zero there).
        n_h, n_w = h // stride, w // stride
        row2, col2 = (row + 2) % n_h, (col - 2) % n_w
        u2, v2 = (col2 + 0.5) * stride - 0.5, (row2 + 0.5) * stride - 0.5
        other_cam = torch.tensor(
            [(u2 - K[0, 0, 2]) / f * depth, (v2 - K[0, 1, 2]) / f * depth, depth]
        )
        # One feature cell to the right, in metres at the object's depth.
        shift = torch.tensor([stride / f * depth, 0.0, 0.0])
        centres = torch.zeros(1, 3, 3)
        centres[0, 1] = (other_cam - centre_cam) / s
        centres[0, 2] = shift / s  # a third point one cell right of the first
        sampled = model.encoder_side_features(tuple(features), level, centres, R, t, s, K)
        assert sampled.shape == (1, 3, channels)
        torch.testing.assert_close(sampled[0, 0], hot)
        assert sampled[0, 1].abs().max() < 1e-6
        assert sampled[0, 2].abs().max() < 1e-6
        # Move the object one cell left: the first point leaves the hot cell, the third lands
        # on it (all samples stay inside the map, clear of RoIAlign's border clamping).
        moved = model.encoder_side_features(tuple(features), level, centres, R, t - shift, s, K)
        assert moved[0, 0].abs().max() < 1e-6
        torch.testing.assert_close(moved[0, 2], hot)
        # Halfway: bilinear weight 1/2 (box of one cell, one sample at its centre).
        half = model.encoder_side_features(tuple(features), level, centres, R, t - shift / 2, s, K)
        torch.testing.assert_close(half[0, 0], hot / 2)
        torch.testing.assert_close(half[0, 2], hot / 2)


def test_encoder_side_transform_averages_the_configured_neighbourhood(tiny):
    """The paper preset's RoI (box of two cells, 2 x 2 samples): each SA level's features are
    RoIAlign over that box on the map of its stride (the naive twin), i.e. a tent-weighted mean
    of the 3 x 3 cells around the point: 1/4 of a hot cell's value at its centre and 1/16 at a
    diagonal neighbour's centre."""
    from glissando.ops.roi import roi_align_points_naive

    paper = GlissandoConfig.paper()
    assert paper.encoder_transform_levels == 5 and paper.roi_sampling_ratio == 2
    assert paper.roi_box_sizes() == tuple(2.0 * s for s in paper.encoder_level_strides())
    config = tiny.replace(roi_box_size=paper.roi_box_size, roi_sampling_ratio=2)
    h, w = 64, 64
    model = GlissandoNet(config.replace(image_size=(h, w)))
    torch.manual_seed(0)
    maps = [torch.randn_like(m) for m in _decoder_maps(config, h, w)]
    f = 60.0
    K = torch.tensor([[[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]])
    R, t, s = torch.eye(3)[None], torch.tensor([[0.01, -0.02, 0.6]]), torch.tensor([0.25])
    centres = torch.rand(1, 7, 3) - 0.5
    uv = (centres[0] * s + t) @ K[0].T
    uv = (uv[:, :2] / uv[:, 2:])[None]
    for level in range(5):
        stride = 2**level
        got = model.encoder_side_features(tuple(maps), level, centres, R, t, s, K)
        want = roi_align_points_naive(
            maps[ENCODER_LEVEL_TO_DECODER_GROUP[level]],
            uv,
            spatial_scale=1.0 / stride,
            box_size=2.0 * stride,
            sampling_ratio=2,
        )
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # The tent weights on a hot cell (level 1, stride 1): centre 1/4, diagonal neighbour 1/16.
    hot = [torch.zeros_like(m) for m in maps]
    hot[4][0, :, 20, 30] = 1.0
    at = torch.tensor([[[30.0, 20.0], [31.0, 21.0], [32.0, 20.0]]])
    z = 0.6
    points = torch.cat([(at[0] - K[0, :2, 2]) / f * z, torch.full((3, 1), z)], dim=1)
    got = model.encoder_side_features(tuple(hot), 0, (points / s)[None], R, torch.zeros(1, 3), s, K)
    torch.testing.assert_close(got[0, :, 0], torch.tensor([0.25, 1 / 16, 0.0]))


def test_pose_changes_encoder_side_features_but_not_decoder_side(tiny):
    torch.manual_seed(0)
    model = GlissandoNet(tiny).eval()
    batch = make_batch(tiny)
    captured: dict[str, list] = {"decoder": [], "encoder": []}
    hooks = [
        m.register_forward_hook(lambda _m, _i, o: captured["decoder"].append(o.detach()))
        for m in model.decoder_transforms
    ]
    # The encoder's global feature (input of fc_mu) includes the encoder-side RoI features.
    hooks.append(
        model.point_encoder.fc_mu.register_forward_hook(
            lambda _m, i, _o: captured["encoder"].append(i[0].detach())
        )
    )
    first = model(**batch)
    moved = dict(batch, translation=batch["translation"] + torch.tensor([0.03, -0.02, 0.05]))
    second = model(**moved)
    for h in hooks:
        h.remove()
    n = len(model.decoder_transforms)
    for a, b in zip(captured["decoder"][:n], captured["decoder"][n:]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(captured["encoder"][0], captured["encoder"][1])
    assert not torch.allclose(first.mu, second.mu)

    # DisEn: the pose has no effect on the encoding at all.
    disen = GlissandoNet(tiny.replace(encoder_transform=False)).eval()
    torch.testing.assert_close(disen(**batch).mu, disen(**moved).mu, rtol=0, atol=0)


def test_ablation_switches_change_exactly_their_part(tiny):
    base = GlissandoNet(tiny)
    names = set(dict(base.named_children()))

    disen = GlissandoNet(tiny.replace(encoder_transform=False))
    assert all(c == 0 for c in disen.point_encoder.extra_channels)
    # Every SA level gets RoI features of its stride's channels (c * 2**level) ...
    c = tiny.unet_base_channels
    assert base.point_encoder.extra_channels == tuple(c * 2**level for level in range(5))
    # ... and the legacy transform only levels 1-4; nothing else changes.
    legacy = GlissandoNet(tiny.legacy_roi())
    assert legacy.point_encoder.extra_channels == (c, 2 * c, 4 * c, 8 * c, 0)
    changed = {
        name for name, p in base.state_dict().items() if legacy.state_dict()[name].shape != p.shape
    }
    assert changed == {"point_encoder.fc_mu.weight", "point_encoder.fc_logvar.weight"}

    disde = GlissandoNet(tiny.replace(decoder_transform=False))
    assert disde.decoder_transforms is None
    assert disde.point_decoder.extra_dims == (0, 0, 0, 0, 0)
    assert base.point_decoder.extra_dims[1:] == tuple(
        tiny.transform_dims[DECODER_LAYER_TO_FEATURE[j]] for j in range(1, 5)
    )

    star = GlissandoNet(tiny.replace(point_encoder=False))
    assert star.point_encoder is None
    assert not any(k.startswith("point_encoder") for k in star.state_dict())

    joint = GlissandoNet(tiny.replace(pose_head="joint"))
    assert hasattr(joint.pose_heads, "pose") and not hasattr(joint.pose_heads, "rotation")
    linear_layers = [m for m in joint.pose_heads.modules() if isinstance(m, torch.nn.Linear)]
    assert len(linear_layers) == len(tiny.pose_hidden) + 1 == 5
    separate = [m for m in base.pose_heads.rotation.modules() if isinstance(m, torch.nn.Linear)]
    assert len(separate) == 5

    image = GlissandoNet(tiny.replace(pose_head="image"))
    first = image.pose_heads.rotation[0][0]
    assert first.in_features == image.unet.bottleneck_channels * tiny.image_pose_pool**2

    none = GlissandoNet(tiny.replace(pose_head="none", scale_head=False)).eval()
    assert none.pose_heads is None and none.scale_head is None
    batch = make_batch(tiny)
    out = none(batch["image"], batch["K_crop"])
    torch.testing.assert_close(out.rotation, torch.eye(3).expand(2, 3, 3))
    torch.testing.assert_close(out.scale, torch.full((2,), tiny.default_scale))

    latent = GlissandoNet(tiny.replace(latent_dim=8))
    assert latent.point_decoder.layers[0][0].in_features == 8
    assert latent.point_encoder.fc_mu.out_features == 8
    # Nothing else changes: same top-level modules for the default and the latent ablation.
    assert set(dict(latent.named_children())) == names


# ------------------------------------------------------------------------------------------------
# pose parameterisation and heads


def test_translation_decode_inverts_encode():
    g = torch.Generator().manual_seed(0)
    b = 16
    K = torch.zeros(b, 3, 3)
    K[:, 0, 0] = 100 + 200 * torch.rand(b, generator=g)
    K[:, 1, 1] = K[:, 0, 0] * (1 + 0.05 * torch.randn(b, generator=g))
    K[:, 0, 1] = 0.5 * torch.randn(b, generator=g)
    K[:, 0, 2] = 64 + 10 * torch.randn(b, generator=g)
    K[:, 1, 2] = 48 + 10 * torch.randn(b, generator=g)
    K[:, 2, 2] = 1
    t = torch.stack(
        [
            0.1 * torch.randn(b, generator=g),
            0.1 * torch.randn(b, generator=g),
            0.3 + torch.rand(b, generator=g),
        ],
        dim=-1,
    ).double()
    params = encode_translation(t, K.double(), (96, 128))
    torch.testing.assert_close(decode_translation(params, K.double(), (96, 128)), t)
    # du, dv locate the projected centre relative to the crop centre, in crop sizes.
    p = (K.double() @ t.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(p[:, 0] / p[:, 2], 63.5 + 128 * params[:, 0])
    torch.testing.assert_close(p[:, 1] / p[:, 2], 47.5 + 96 * params[:, 1])


def test_translation_parameters_are_crop_and_zoom_invariant():
    """The same object seen at different depths and image positions, each cropped around itself
    with a box proportional to its image size, gives the same head targets."""
    from glissando.geometry import crop_intrinsics, project_points

    K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
    size = (64, 64)
    targets = []
    for t in ([0.0, 0.0, 0.6], [0.1, -0.05, 0.6], [0.0, 0.0, 1.2], [-0.2, 0.1, 0.9]):
        t = np.array(t)
        centre = project_points(t[None], K)[0]
        side = 0.25 * 577.5 / t[2]  # crop side in pixels ~ a 0.25 m extent at depth z
        box = np.array(
            [centre[0] - side / 2, centre[1] - side / 2, centre[0] + side / 2, centre[1] + side / 2]
        )
        K_crop = torch.as_tensor(crop_intrinsics(K, box, size), dtype=torch.float64)
        targets.append(encode_translation(torch.as_tensor(t)[None], K_crop[None], size)[0])
    for other in targets[1:]:
        torch.testing.assert_close(other, targets[0], atol=1e-9, rtol=0)
    torch.testing.assert_close(targets[0][2], torch.tensor(math.log(0.25), dtype=torch.float64))


def test_quaternion_normalisation_and_initial_pose_are_sane(tiny):
    q = torch.tensor([[0.0, 0.0, 0.0, -2.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    n = normalize_quaternion(q)
    torch.testing.assert_close(n[0], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    torch.testing.assert_close(n[1], torch.full((4,), 0.5))
    assert torch.isfinite(n).all()
    torch.manual_seed(0)
    model = GlissandoNet(tiny).eval()
    batch = make_batch(tiny)
    out = model(batch["image"], batch["K_crop"])
    # At initialisation: ~identity rotation, crop-centred translation at the initial depth ratio,
    # scale ~ init_scale.
    angle = torch.acos(((out.rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert angle.max() < math.radians(2)
    expected = decode_translation(
        torch.tensor([[0.0, 0.0, math.log(tiny.init_depth_ratio)]]).expand(2, 3),
        batch["K_crop"],
        tiny.image_size,
    )
    torch.testing.assert_close(out.translation, expected, atol=0.02, rtol=0.05)
    torch.testing.assert_close(out.scale, torch.full((2,), tiny.init_scale), atol=0.01, rtol=0.05)
    # Points start spread out inside the canonical box.
    assert out.points.abs().max() <= 0.5 and out.points.std() > 0.05


# ------------------------------------------------------------------------------------------------
# paper network, breakdown, fast inference


def test_paper_config_has_67_million_parameters():
    with torch.device("meta"):
        model = GlissandoNet(GlissandoConfig.paper())
    breakdown = parameter_breakdown(model)
    total = breakdown["total"]
    assert abs(total - 67e6) / 67e6 < 0.10, total
    assert total == sum(v for k, v in breakdown.items() if "." not in k and k != "total")
    table = format_parameter_breakdown(breakdown)
    assert "| **total** |" in table and "`point_decoder`" in table


@pytest.mark.slow
def test_paper_forward_batch_1():
    torch.manual_seed(0)
    config = GlissandoConfig.paper()
    model = GlissandoNet(config).eval()
    batch = make_batch(config, b=1)
    with torch.inference_mode():
        out = model(batch["image"], batch["K_crop"])
        trained = model(**batch)
    assert out.points.shape == (1, 2048, 3) and out.translation.shape == (1, 3)
    assert trained.mu.shape == (1, 256)
    assert all(torch.isfinite(v).all() for v in out if v is not None)


@pytest.mark.parametrize("name", ["default", "pose_image", "pose_joint", "disde", "no_scale"])
def test_fast_inference_matches_the_model(name, tiny):
    config = tiny.replace(**ABLATIONS[name])
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    # Non-trivial GroupNorm affine parameters, so that folding them would be tested.
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    fast = fast_inference(model)
    for seed in (0, 1):
        batch = make_batch(config, b=3, seed=seed)
        with torch.no_grad():
            ref = model(batch["image"], batch["K_crop"])
        got = fast(batch["image"], batch["K_crop"])
        for a, b in zip(ref, got):
            if a is None:
                assert b is None
            else:
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    assert fast.point_encoder is None
    # The original model is left as it was.
    assert model.point_encoder is not None


@pytest.mark.parametrize("frozen", [True, False])
def test_fast_inference_frozen_graph_serves_every_batch_size(tiny, frozen):
    # The first call traces (at batch 1); later calls of other sizes run the frozen graph.
    torch.manual_seed(0)
    # Groups of >= 4 channels keep float32 rounding of the layouts far inside 1e-5
    # (tests/_tiny_model.py); the category head adds an output to carry through the graph.
    config = tiny.replace(num_categories=3, gn_min_group_channels=4)
    model = GlissandoNet(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    fast = fast_inference(model, frozen=frozen)
    assert fast.frozen is frozen
    for b, seed in ((1, 0), (1, 1), (4, 2), (2, 3)):
        batch = make_batch(config, b=b, seed=seed)
        with torch.no_grad():
            ref = model(batch["image"], batch["K_crop"])
        got = fast(batch["image"], batch["K_crop"])
        assert isinstance(got, GlissandoOutput)
        for name, a, c in zip(GlissandoOutput._fields, ref, got):
            if a is None:
                assert c is None, name
            else:
                assert c.shape == a.shape, name
                torch.testing.assert_close(c, a, rtol=1e-5, atol=1e-5, msg=name)
    # One frozen TorchScript graph (for this device and dtype), or none at all.
    graphs = [g for g, _ in fast._graphs.values()]
    assert len(graphs) == int(frozen)
    assert all(isinstance(g, torch.jit.ScriptModule) for g in graphs)
    with pytest.raises(ValueError, match="image must be"):
        fast(torch.rand(1, 3, 8, 8), batch["K_crop"][:1])


def test_category_head_and_batch_norm_option(tiny):
    """``num_categories`` adds logits from the pooled bottleneck; ``image_norm="batch"`` puts
    BatchNorm in the U-Net only; both are off by default and validated."""
    assert GlissandoNet(tiny).category_head is None
    assert GlissandoNet(tiny)(**make_batch(tiny)).category_logits is None
    config = tiny.replace(num_categories=6, image_norm="batch")
    torch.manual_seed(0)
    model = GlissandoNet(config)
    unet_bn = [m for m in model.unet.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    rest_bn = [
        m
        for name, child in model.named_children()
        if name != "unet"
        for m in child.modules()
        if isinstance(m, torch.nn.BatchNorm2d)
    ]
    assert unet_bn and not rest_bn
    assert not [m for m in model.unet.modules() if isinstance(m, torch.nn.GroupNorm)]
    batch = make_batch(config, b=3)
    out = model(**batch)
    assert out.category_logits.shape == (3, 6)
    # The logits are a linear map of the globally pooled bottleneck.
    model.eval()
    out = model(**batch)
    bottleneck = model.unet((batch["image"] - model.image_mean) / model.image_std).bottleneck
    expected = model.category_head(bottleneck.mean(dim=(2, 3)))
    torch.testing.assert_close(out.category_logits, expected)
    # Initially near-uniform, and the head's gradient reaches the U-Net encoder.
    model.train()
    logits = model(**batch).category_logits
    assert logits.abs().max() < 1.0
    torch.nn.functional.cross_entropy(logits, torch.tensor([0, 1, 5])).backward()
    assert model.unet.stem[0].weight.grad.abs().sum() > 0
    with pytest.raises(UserError, match="image_norm"):
        tiny.replace(image_norm="layer")
    with pytest.raises(UserError, match="num_categories"):
        tiny.replace(num_categories=-1)


@pytest.mark.parametrize("to_decoder", [False, True])
def test_category_probabilities_reach_the_decoder_only_when_asked(tiny, to_decoder):
    config = tiny.replace(num_categories=4, category_to_decoder=to_decoder)
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    batch = make_batch(config, b=2)
    image, K = batch["image"], batch["K_crop"]
    with torch.no_grad():
        before = model(image, K).points
        model.category_head.bias.copy_(torch.tensor([5.0, -5.0, 0.0, 0.0]))
        after = model(image, K).points
    assert torch.equal(before, after) != to_decoder
    with pytest.raises(UserError, match="category_to_decoder"):
        tiny.replace(category_to_decoder=True)


def test_category_templates_add_the_probability_mix_of_learned_clouds(tiny):
    """``category_templates``: output = decoder points + sum_c p_c T_c, T zero at first; the
    templates and the category head get gradient from the shape alone."""
    assert GlissandoNet(tiny.replace(num_categories=3)).category_templates is None
    config = tiny.replace(num_categories=3, category_templates=True)
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    reference = GlissandoNet(tiny.replace(num_categories=3)).eval()
    reference.load_state_dict(
        {k: v for k, v in model.state_dict().items() if k != "category_templates"}
    )
    assert model.category_templates.shape == (3, config.num_points, 3)
    assert torch.count_nonzero(model.category_templates) == 0
    for b in (1, 4):
        batch = make_batch(config, b=b)
        image, K = batch["image"], batch["K_crop"]
        with torch.no_grad():
            torch.testing.assert_close(model(image, K).points, reference(image, K).points)
            templates = torch.randn_like(model.category_templates)
            model.category_templates.copy_(templates)
            out = model(image, K)
            probs = torch.softmax(out.category_logits, dim=1)
            expected = reference(image, K).points.clone()
            for i in range(b):  # the slow way: a per-sample, per-category sum
                for c in range(3):
                    expected[i] += probs[i, c] * templates[c]
            torch.testing.assert_close(out.points, expected)
            model.category_templates.zero_()
    model.train()
    out = model(**make_batch(config, b=2))
    out.points.square().sum().backward()
    assert model.category_templates.grad.abs().sum() > 0
    model.zero_grad()
    with torch.no_grad():
        model.category_templates.normal_()
    model(**make_batch(config, b=2)).points.square().sum().backward()
    assert model.category_head.weight.grad.abs().sum() > 0
    with pytest.raises(UserError, match="category_templates"):
        tiny.replace(category_templates=True)


def test_category_input_replaces_the_head_probabilities_by_the_given_one_hot(tiny):
    """``category_input``: the templates and the decoder see the one-hot of ``category_id``
    (1-based), not the head's probabilities; the head still gives logits."""
    config = tiny.replace(
        num_categories=3, category_templates=True, category_to_decoder=True, category_input=True
    )
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()
    with torch.no_grad():
        model.category_templates.normal_()
    batch = make_batch(config, b=4)
    image, K = batch["image"], batch["K_crop"]
    ids = torch.tensor([1, 3, 2, 3])
    with torch.no_grad():
        out = model(image, K, category_id=ids)
        assert out.category_logits.shape == (4, 3)
        # The head no longer decides the shape: a strong bias changes the logits only.
        model.category_head.bias.copy_(torch.tensor([9.0, -9.0, 0.0]))
        again = model(image, K, category_id=ids)
        torch.testing.assert_close(again.points, out.points)
        assert not torch.allclose(again.category_logits, out.category_logits)
        # The slow way: the same network with probabilities forced to the one-hot.
        free = GlissandoNet(config.replace(category_input=False)).eval()
        free.load_state_dict(model.state_dict())
        free.category_head.weight.zero_()
        for i, k in enumerate(ids.tolist()):
            free.category_head.bias.copy_(torch.full((3,), -60.0))
            free.category_head.bias[k - 1] = 60.0
            expected = free(image[i : i + 1], K[i : i + 1]).points[0]
            torch.testing.assert_close(out.points[i], expected, rtol=1e-5, atol=1e-5)
        other = model(image, K, category_id=torch.tensor([2, 3, 2, 1])).points
        assert torch.equal(other[2], out.points[2]) and not torch.allclose(other[0], out.points[0])
    for bad, message in (
        (None, "pass category_id"),
        (torch.tensor([1, 2]), "shape"),
        (torch.tensor([1.0, 2.0, 3.0, 1.0]), "integer"),
        (torch.tensor([0, 1, 2, 3]), r"1\.\.3"),
        (torch.tensor([1, 2, 3, 4]), r"1\.\.3"),
    ):
        with pytest.raises(ValueError, match=message):
            model(image, K, category_id=bad)
    # Models without the switch ignore a given category.
    plain = GlissandoNet(config.replace(category_input=False)).eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(image, K, category_id=ids).points, plain(image, K).points)
    with pytest.raises(UserError, match="category_input"):
        tiny.replace(category_input=True)
    fast = fast_inference(model)
    torch.testing.assert_close(
        fast(image, K, ids).points, model(image, K, category_id=ids).points, rtol=1e-5, atol=1e-5
    )
