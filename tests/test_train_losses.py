"""Losses (paper eq. 6) and the training-config machinery: fast, no data, no training."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from glissando.errors import UserError
from glissando.geometry import canonicalize_symmetric_rotation
from glissando.losses import (
    LossConfig,
    glissando_loss,
    kl_divergence,
    log_scale_loss,
    per_point_pose_loss,
    per_point_pose_loss_naive,
    target_rotation,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def pose_inputs(B: int, N: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(B, N, 3, generator=g, dtype=torch.float64) - 0.5
    R_pred, R_gt = random_rotations(B, g), random_rotations(B, g)
    t_pred = torch.randn(B, 3, generator=g, dtype=torch.float64)
    t_gt = torch.randn(B, 3, generator=g, dtype=torch.float64)
    s_pred = 0.1 + torch.rand(B, generator=g, dtype=torch.float64)
    s_gt = 0.1 + torch.rand(B, generator=g, dtype=torch.float64)
    return points, R_pred, t_pred, s_pred, R_gt, t_gt, s_gt


@pytest.mark.parametrize("B,N", [(1, 1), (2, 7), (3, 33)])
def test_per_point_loss_matches_naive_values_and_gradients(B, N):
    inputs = pose_inputs(B, N, seed=B * 100 + N)
    fast_in = [x.clone().requires_grad_(True) for x in inputs]
    slow_in = [x.clone().requires_grad_(True) for x in inputs]
    fast = per_point_pose_loss(*fast_in)
    slow = per_point_pose_loss_naive(*slow_in)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-12)
    weights = torch.arange(1, B + 1, dtype=torch.float64)
    (fast * weights).sum().backward()
    (slow * weights).sum().backward()
    for a, b in zip(fast_in, slow_in):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-8, atol=1e-10)


def test_per_point_loss_is_the_metric_offset_for_a_pure_translation_error():
    points, _, _, _, R, t, s = pose_inputs(2, 50, seed=1)
    offset = torch.tensor([[0.03, 0.0, -0.04], [0.0, 0.1, 0.0]], dtype=torch.float64)
    loss = per_point_pose_loss(points, R, t + offset, s, R, t, s)
    torch.testing.assert_close(loss, offset.norm(dim=-1), rtol=1e-9, atol=1e-9)
    assert per_point_pose_loss(points, R, t, s, R, t, s).max() < 1e-5


def test_per_point_loss_rejects_bad_shapes():
    points, R_pred, t_pred, s_pred, R_gt, t_gt, s_gt = pose_inputs(2, 5, seed=2)
    with pytest.raises(ValueError, match="t_pred must have shape"):
        per_point_pose_loss(points, R_pred, t_pred[:, :2], s_pred, R_gt, t_gt, s_gt)
    with pytest.raises(ValueError, match="points must be"):
        per_point_pose_loss(points[0], R_pred, t_pred, s_pred, R_gt, t_gt, s_gt)


def test_kl_divergence_matches_torch_distributions():
    g = torch.Generator().manual_seed(3)
    mu = torch.randn(4, 9, generator=g, dtype=torch.float64)
    logvar = torch.randn(4, 9, generator=g, dtype=torch.float64)
    posterior = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    prior = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    expected = torch.distributions.kl_divergence(posterior, prior).mean(dim=-1)
    torch.testing.assert_close(kl_divergence(mu, logvar), expected)
    assert kl_divergence(torch.zeros(2, 3), torch.zeros(2, 3)).abs().max() == 0


def test_log_scale_loss():
    s_pred = torch.tensor([0.2, 0.1, 0.4])
    s_gt = torch.tensor([0.2, 0.2, 0.2])
    torch.testing.assert_close(
        log_scale_loss(s_pred, s_gt), torch.tensor([0.0, math.log(2), math.log(2)])
    )


def test_symmetric_targets_keep_the_axis_and_are_canonical():
    g = torch.Generator().manual_seed(4)
    R = random_rotations(6, g)
    symmetric = torch.tensor([True, False, True, True, False, True])
    target = target_rotation(R, symmetric, "canonicalize")
    # The symmetry axis R @ e_y is unchanged, the rotation stays in SO(3), and it is canonical.
    torch.testing.assert_close(target[..., :, 1], R[..., :, 1])
    torch.testing.assert_close(
        target @ target.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand(6, 3, 3)
    )
    canon = target[symmetric]
    torch.testing.assert_close(canon[:, 0, 2], canon[:, 2, 0])
    assert bool((canon[:, 0, 0] + canon[:, 2, 2] >= 0).all())
    torch.testing.assert_close(target[~symmetric], R[~symmetric])
    assert torch.equal(target_rotation(R, symmetric, "none"), R)
    # Two rotations that differ by a spin about y share one target.
    c, s = math.cos(0.7), math.sin(0.7)
    spin = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=R.dtype)
    torch.testing.assert_close(
        canonicalize_symmetric_rotation(R @ spin), canonicalize_symmetric_rotation(R)
    )


def _fake_output(B, N, D, seed, mu=True):
    g = torch.Generator().manual_seed(seed)
    return SimpleNamespace(
        points=torch.rand(B, N, 3, generator=g) - 0.5,
        rotation=random_rotations(B, g).float(),
        translation=torch.randn(B, 3, generator=g),
        scale=0.1 + torch.rand(B, generator=g),
        mu=torch.randn(B, D, generator=g) if mu else None,
        logvar=torch.randn(B, D, generator=g) if mu else None,
    )


def _fake_batch(B, N, seed):
    g = torch.Generator().manual_seed(seed)
    return {
        "points": torch.rand(B, N, 3, generator=g) - 0.5,
        "R": random_rotations(B, g).float(),
        "t": torch.randn(B, 3, generator=g),
        "s": 0.1 + torch.rand(B, generator=g),
        "symmetric": torch.tensor([False] * B),
    }


@pytest.mark.parametrize("shape", ["emd", "chamfer"])
def test_total_loss_is_the_weighted_sum_of_its_terms(shape):
    from glissando import ops

    output, batch = _fake_output(3, 16, 8, seed=5), _fake_batch(3, 16, seed=6)
    config = LossConfig(shape=shape, w_shape=2.0, w_kld=3.0, w_pose=5.0, w_scale=7.0)
    terms = glissando_loss(output, batch, config)
    expected_total = 2 * terms["shape"] + 3 * terms["kld"] + 5 * terms["pose"] + 7 * terms["scale"]
    torch.testing.assert_close(terms["loss"], expected_total)
    if shape == "emd":
        reference = ops.emd(output.points, batch["points"], method="auction").mean()
    else:
        reference = ops.chamfer_distance(output.points, batch["points"]).mean()
    torch.testing.assert_close(terms["shape"], reference)
    torch.testing.assert_close(terms["kld"], kl_divergence(output.mu, output.logvar).mean())
    pose = per_point_pose_loss(
        batch["points"],
        output.rotation,
        output.translation,
        output.scale,
        batch["R"],
        batch["t"],
        batch["s"],
    ).mean()
    torch.testing.assert_close(terms["pose"], pose)


def test_loss_without_encoder_has_zero_kld_and_bad_configs_fail():
    output, batch = _fake_output(2, 8, 4, seed=7, mu=False), _fake_batch(2, 8, seed=8)
    terms = glissando_loss(output, batch, LossConfig(shape="chamfer"))
    assert float(terms["kld"]) == 0.0
    with pytest.raises(ValueError, match="loss.shape"):
        LossConfig(shape="l2")
    with pytest.raises(ValueError, match="loss.w_pose"):
        LossConfig(w_pose=-1.0)
    with pytest.raises(ValueError, match="EMD needs as many"):
        glissando_loss(output, _fake_batch(2, 9, seed=9), LossConfig(shape="emd"))


# --------------------------------------------------------------------------------------------------
# Configs


def test_every_shipped_config_resolves_and_builds_a_model_config():
    from glissando.train.config import load_config, model_config_from

    paths = sorted(CONFIGS.glob("*.yaml")) + sorted((CONFIGS / "ablations").glob("*.yaml"))
    assert {p.name for p in paths} >= {"nocs.yaml", "pix3d.yaml", "objectron.yaml", "demo.yaml"}
    for path in paths:
        config = load_config(path)
        model_config_from(config["model"])


def test_paper_settings_are_in_the_configs():
    from glissando.train.config import load_config, model_config_from

    nocs = load_config(CONFIGS / "nocs.yaml")
    assert nocs["trainer"]["batch_size"] == 128 and nocs["trainer"]["max_epochs"] == 180
    assert nocs["optim"]["lr"] == 1e-4 and nocs["optim"]["milestones"] == [100, 130, 160]
    assert nocs["optim"]["gammas"] == [0.1, 0.1, 0.1] and nocs["loss"]["shape"] == "emd"
    assert set(nocs["data"]["train_splits"]) == {"camera_train", "real_train"}
    pix3d = load_config(CONFIGS / "pix3d.yaml")
    assert pix3d["trainer"]["batch_size"] == 32 and pix3d["trainer"]["max_epochs"] == 160
    assert pix3d["optim"]["milestones"] == [110, 150] and pix3d["optim"]["gammas"] == [0.5, 0.2]
    assert model_config_from(pix3d["model"]).num_points == 10000
    objectron = load_config(CONFIGS / "objectron.yaml")
    assert objectron["loss"]["w_shape"] == 0 and objectron["loss"]["w_kld"] == 0
    assert model_config_from(objectron["model"]).point_encoder is False
    assert model_config_from(load_config(CONFIGS / "demo.yaml")["model"]) is not None


def test_each_ablation_changes_the_switch_it_is_named_for():
    from glissando.train.config import load_config, model_config_from

    base = load_config(CONFIGS / "nocs.yaml")
    base_model = model_config_from(base["model"])
    expectations = {
        "disen.yaml": lambda c, m: m.encoder_transform is False,
        "disde.yaml": lambda c, m: m.decoder_transform is False,
        "no_point_encoder.yaml": lambda c, m: m.point_encoder is False,
        "pose_after_image_encoder.yaml": lambda c, m: m.pose_head == "image",
        "pose_joint.yaml": lambda c, m: m.pose_head == "joint",
        "no_pose.yaml": lambda c, m: m.pose_head == "none" and c["loss"]["w_pose"] == 0,
        "chamfer_loss.yaml": lambda c, m: c["loss"]["shape"] == "chamfer",
        "latent_32.yaml": lambda c, m: m.latent_dim == 32,
        "latent_1024.yaml": lambda c, m: m.latent_dim == 1024,
        "no_scale_head.yaml": lambda c, m: m.scale_head is False,
    }
    for name, check in expectations.items():
        config = load_config(CONFIGS / "ablations" / name)
        model = model_config_from(config["model"])
        assert check(config, model), name
        assert config["optim"] == base["optim"], name  # inherited through `base:`
    assert base_model.latent_dim == 256


def test_overrides_are_yaml_parsed_dotted_keys_and_unknown_keys_fail(tmp_path):
    from glissando.train.config import load_config, parse_overrides

    tree = parse_overrides(
        [
            "trainer.max_epochs=3",
            "model.latent_dim=64",
            "optim.milestones=[1, 2]",
            "data.categories=[mug, can]",
            "trainer.gradient_clip_val=null",
        ]
    )
    assert tree == {
        "trainer": {"max_epochs": 3, "gradient_clip_val": None},
        "model": {"latent_dim": 64},
        "optim": {"milestones": [1, 2]},
        "data": {"categories": ["mug", "can"]},
    }
    config = load_config(CONFIGS / "demo.yaml", ["trainer.max_epochs=3", "model.latent_dim=32"])
    assert config["trainer"]["max_epochs"] == 3 and config["model"]["latent_dim"] == 32
    with pytest.raises(UserError, match="unknown config key 'trainer.max_epoch'"):
        load_config(CONFIGS / "demo.yaml", ["trainer.max_epoch=3"])
    with pytest.raises(UserError, match="model.latent"):
        load_config(CONFIGS / "demo.yaml", ["model.latent=3"])
    with pytest.raises(UserError, match="KEY=VALUE"):
        parse_overrides(["trainer.max_epochs"])
    with pytest.raises(UserError, match="optim.milestones .* same length"):
        load_config(CONFIGS / "demo.yaml", ["optim.milestones=[1, 2, 3]"])
    with pytest.raises(UserError, match="trainer.batch_size must be an integer"):
        load_config(CONFIGS / "demo.yaml", ["trainer.batch_size=0"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("trainer: [1, 2\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_config(bad)
    with pytest.raises(UserError, match="config file not found"):
        load_config(tmp_path / "missing.yaml")


def test_base_chain_and_saved_config_round_trip(tmp_path):
    from glissando.train.config import load_config, save_config

    (tmp_path / "a.yaml").write_text("name: a\ntrainer:\n  max_epochs: 7\n  batch_size: 8\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nname: b\ntrainer:\n  max_epochs: 9\n")
    config = load_config(tmp_path / "b.yaml")
    assert config["name"] == "b" and config["trainer"]["max_epochs"] == 9
    assert config["trainer"]["batch_size"] == 8
    save_config(config, tmp_path / "run" / "config.yaml")
    assert load_config(tmp_path / "run" / "config.yaml") == config
    (tmp_path / "c.yaml").write_text("base: d.yaml\n")
    (tmp_path / "d.yaml").write_text("base: c.yaml\n")
    with pytest.raises(UserError, match="circular"):
        load_config(tmp_path / "c.yaml")


def test_lr_factor_warmup_and_epoch_milestones():
    from glissando.train.module import LrFactor

    factor = LrFactor([110, 150], [0.5, 0.2], warmup_steps=0, steps_per_epoch=1)
    assert [factor(e) for e in (0, 109, 110, 149, 150, 159)] == pytest.approx(
        [1, 1, 0.5, 0.5, 0.1, 0.1]
    )
    warm = LrFactor([2], [0.1], warmup_steps=10, steps_per_epoch=10)
    assert warm(0) == pytest.approx(0.01) and warm(5) == pytest.approx(0.01 + 0.99 * 0.5)
    assert warm(10) == pytest.approx(1.0) and warm(19) == pytest.approx(1.0)
    assert warm(20) == pytest.approx(0.1)  # epoch 2 = step 20 with 10 steps per epoch


def test_decoupled_pose_loss_equals_the_paper_form_when_translation_and_scale_are_right():
    from glissando.losses import decoupled_pose_loss

    points, R_pred, t_pred, s_pred, R_gt, t_gt, s_gt = pose_inputs(3, 40, seed=11)
    coupled = per_point_pose_loss(points, R_pred, t_gt, s_gt, R_gt, t_gt, s_gt)
    # (up to the 1e-6 that the epsilon under the translation norm's square root adds)
    torch.testing.assert_close(
        decoupled_pose_loss(points, R_pred, t_gt, R_gt, t_gt, s_gt), coupled, rtol=0, atol=2e-6
    )
    # A pure translation error adds its length; the rotation part keeps its gradient.
    offset = torch.tensor([[0.3, 0.0, 0.4]] * 3, dtype=torch.float64)
    torch.testing.assert_close(
        decoupled_pose_loss(points, R_pred, t_gt + offset, R_gt, t_gt, s_gt), coupled + 0.5
    )
    R = R_pred.clone().requires_grad_(True)
    far = t_gt + torch.tensor([[5.0, 0.0, 0.0]] * 3, dtype=torch.float64)
    decoupled_pose_loss(points, R, far, R_gt, t_gt, s_gt).sum().backward()
    assert R.grad.abs().max() > 1e-3
    # rotation_weight scales the rotation part only.
    torch.testing.assert_close(
        decoupled_pose_loss(points, R_pred, t_gt + offset, R_gt, t_gt, s_gt, rotation_weight=3.0),
        3.0 * coupled + 0.5,
        rtol=0,
        atol=1e-5,
    )
    output, batch = _fake_output(2, 8, 4, seed=3), _fake_batch(2, 8, seed=4)
    base = dict(shape="chamfer", pose_form="decoupled")
    one = glissando_loss(output, batch, LossConfig(**base))["pose"]
    two = glissando_loss(output, batch, LossConfig(**base, rotation_weight=2.0))["pose"]
    assert float(two) > float(one)
    with pytest.raises(ValueError, match="loss.rotation_weight"):
        LossConfig(rotation_weight=-1.0)
    with pytest.raises(ValueError, match="loss.pose_form"):
        LossConfig(pose_form="split")


def test_category_term_is_the_cross_entropy_of_one_based_ids_and_checks_its_inputs():
    output = _fake_output(3, 8, 4, seed=11)
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 0.0], [-3.0, 1.0, 4.0]])
    output.category_logits = logits
    batch = {**_fake_batch(3, 8, seed=12), "category_id": torch.tensor([1, 3, 2])}
    config = LossConfig(shape="chamfer", w_category=0.5)
    terms = glissando_loss(output, batch, config)
    # By hand: -log softmax(logits)[row, id - 1], averaged.
    log_p = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    expected = -(log_p[0, 0] + log_p[1, 2] + log_p[2, 1]) / 3
    torch.testing.assert_close(terms["category"], expected)
    without = glissando_loss(output, batch, LossConfig(shape="chamfer"))
    assert float(without["category"]) == 0.0
    torch.testing.assert_close(terms["loss"] - without["loss"], 0.5 * expected)
    with pytest.raises(ValueError, match=r"category_id must be in 1\.\.3"):
        glissando_loss(output, {**batch, "category_id": torch.tensor([1, 4, 2])}, config)
    with pytest.raises(ValueError, match="model.num_categories"):
        output.category_logits = None
        glissando_loss(output, batch, config)
    with pytest.raises(ValueError, match="loss.w_category"):
        LossConfig(w_category=-1.0)


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.milestones=5", "optim.milestones must be a list of epochs"),
        ("optim.milestones=[10, abc]", "optim.milestones must be a list of epochs"),
        ("optim.gammas=abc", "optim.gammas must be a list of numbers"),
        ("optim.gammas={}", "optim.gammas must be a list of numbers"),
        ("seed=1000000000000000000000000000000", r"seed must be an integer in 0 \.\. 2\*\*32"),
        ("trainer.max_epochs=-1", "both -1"),
        ("optim.lr=true", r"optim.lr must be a number > 0, got True"),
        ("optim.lr=.inf", r"optim.lr must be a number > 0, got inf"),
        ("trainer.batch_size=" + "1" + "0" * 30, r"trainer.batch_size must be an integer in 1"),
        ("trainer.devices=-1.0", r"trainer.devices must be auto, -1 \(every GPU\) or"),
        ("trainer.devices=-1", r"trainer.devices -1 means every GPU, and this run is on the CPU"),
        ("trainer.precision=16.0", r"trainer.precision must be one of .*got 16\.0"),
        ("data.train_splits=[null]", r"data.train_splits must be a non-empty list of split"),
        ("data.num_workers=2000000000", r"data.num_workers must be an integer in 0 \.\. 1024"),
        ("data.num_points=2000000000", r"data.num_points must be null or at most 100,000"),
        ("model.num_points=2000000000", r"num_points must be at most 100,000 points"),
        ("model.point_encoder=abc", r"point_encoder must be of the kind of its default"),
        ("model.pose_hidden=[.nan]", r"pose_hidden must be of the kind of its default"),
        ("loss.w_pose=true", r"loss.w_pose must be a finite number >= 0, got True"),
        ("loss.emd_method=abc", r"loss.emd_method must be one of"),
        ("model.num_categories=2000000000", r"asks for a network of [\d,]+ parameters"),
        ("model.image_pose_pool=200000", r"asks for a network of [\d,]+ parameters"),
    ],
)
def test_training_config_values_of_the_wrong_kind_are_user_errors(override, message):
    """Each of these once reached a Python error inside training (len() of an int, a seed numpy
    cannot take, int(inf) epochs, islice() of a 10**30 batch, Lightning's TypeError for -1 CPU
    devices or "No precision set" for 16.0) or was taken silently (lr true as 1.0, a null
    training split, a loss weight true as 1, model.point_encoder: abc as true, 2e9 points
    allocated or 2e9 DataLoader workers started minutes into the run): each is one message
    naming the file and the key before any work."""
    from glissando.train.config import load_config

    with pytest.raises(UserError, match=message) as error:
        load_config(CONFIGS / "demo.yaml", [override])  # validates the resolved config
    assert str(error.value).startswith(f"{CONFIGS / 'demo.yaml'} + --set: "), error.value


def test_num_points_bound_admits_the_bound_and_refuses_one_more():
    """The bound on num_points is the documented one (not lower: 100,000 points builds), and
    the ground-truth points of data.num_points share it."""
    from glissando.model import GlissandoConfig
    from glissando.model.config import MAX_NUM_POINTS
    from glissando.train.config import load_config

    assert MAX_NUM_POINTS == 100_000
    assert GlissandoConfig.tiny().replace(num_points=MAX_NUM_POINTS).num_points == MAX_NUM_POINTS
    with pytest.raises(UserError, match=r"GlissandoConfig.num_points must be at most 100,000"):
        GlissandoConfig.tiny().replace(num_points=MAX_NUM_POINTS + 1)
    config = load_config(CONFIGS / "demo.yaml", [f"data.num_points={MAX_NUM_POINTS}"])
    assert config["data"]["num_points"] == MAX_NUM_POINTS
