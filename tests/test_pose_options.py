"""Pose options beyond the paper (docs/model.md, "Pose options"): the 6D rotation, the
allocentric frame, the symmetry-aware rotation loss and the category-mean pose prior."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from glissando import metrics
from glissando.categories import rotation_symmetric
from glissando.errors import UserError
from glissando.geometry import crop_intrinsics, quaternion_to_matrix, rotation_y
from glissando.losses import (
    LossConfig,
    glissando_loss,
    symmetry_aware_rotation_loss,
    symmetry_aware_rotation_loss_naive,
)
from glissando.model import GlissandoConfig, GlissandoNet, decode_translation
from glissando.model.heads import (
    camera_to_allocentric,
    rotation_from_6d,
    viewing_ray_quaternion,
)
from glissando.train.data import fit_pose_prior


def random_rotations(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=dtype)
    return quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True))


def gram_schmidt_naive(raw: torch.Tensor) -> torch.Tensor:
    """Textbook Gram-Schmidt of the two columns of each ``(3, 2)`` block, one sample at a time."""
    out = []
    for m in raw.reshape(-1, 3, 2):
        a, b = m[:, 0], m[:, 1]
        x = a / a.norm()
        y = b - (x @ b) * x
        y = y / y.norm()
        out.append(torch.stack([x, y, torch.linalg.cross(x, y)], dim=1))
    return torch.stack(out)


def demo_like_config(**changes) -> GlissandoConfig:
    return GlissandoConfig.tiny().replace(
        num_categories=6, category_input=True, point_encoder=False, **changes
    )


# --- 6D rotation ---------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 7, 64])
def test_6d_rotation_matches_the_textbook_gram_schmidt_in_value_and_gradient(n):
    raw = torch.randn(n, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(n))
    raw.requires_grad_(True)
    fast, slow = rotation_from_6d(raw), gram_schmidt_naive(raw)
    torch.testing.assert_close(fast, slow)
    weights = torch.randn_like(fast)
    (g_fast,) = torch.autograd.grad((fast * weights).sum(), raw)
    (g_slow,) = torch.autograd.grad((slow * weights).sum(), raw)
    torch.testing.assert_close(g_fast, g_slow)
    eye = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    torch.testing.assert_close(fast.transpose(1, 2) @ fast, eye)
    torch.testing.assert_close(torch.linalg.det(fast), torch.ones(n, dtype=torch.float64))


def test_the_untrained_6d_head_predicts_the_identity_and_keeps_a_matching_quaternion():
    model = GlissandoNet(demo_like_config(rotation_repr="6d")).eval()
    image = torch.rand(3, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(3, 1, 1)
    out = model(image, K, category_id=torch.tensor([1, 2, 3]))
    # Output weights of std 1e-3: within a few 1e-3 of the bias, the identity.
    assert (out.rotation - torch.eye(3)).abs().max() < 0.05
    torch.testing.assert_close(
        quaternion_to_matrix(out.quaternion), out.rotation, atol=1e-5, rtol=0
    )
    assert out.quaternion.shape == (3, 4) and bool((out.quaternion[:, 3] >= 0).all())


def test_unknown_rotation_options_are_errors_naming_the_field():
    with pytest.raises(UserError, match="rotation_repr"):
        GlissandoConfig.tiny().replace(rotation_repr="euler")
    with pytest.raises(UserError, match="rotation_frame"):
        GlissandoConfig.tiny().replace(rotation_frame="object")


# --- allocentric rotation ------------------------------------------------------------------------


def test_viewing_ray_quaternion_takes_the_optical_axis_onto_the_crop_centre_ray():
    K = torch.tensor(
        [[[60.0, 0, 31.5], [0, 60, 31.5], [0, 0, 1]], [[60.0, 0, -90.0], [0, 55, 140.0], [0, 0, 1]]]
    )
    R = quaternion_to_matrix(viewing_ray_quaternion(K, (64, 64)))
    centre = torch.tensor([31.5, 31.5, 1.0])
    for k in range(2):
        ray = torch.linalg.solve(K[k], centre)
        torch.testing.assert_close(R[k] @ torch.tensor([0.0, 0, 1]), ray / ray.norm())
    # The principal point at the crop centre: no rotation at all.
    torch.testing.assert_close(R[0], torch.eye(3))


@pytest.mark.parametrize("pixel", [(320.0, 240.0), (40.0, 60.0), (600.0, 420.0), (100.0, 400.0)])
def test_an_object_moved_across_the_image_keeps_its_allocentric_target(pixel):
    """The object slides along with its viewing ray (so a crop of it looks the same): its
    camera-frame rotation changes, its allocentric rotation in a crop centred on it does not."""
    K = np.array([[591.0, 0, 322.0], [0, 590.0, 244.0], [0, 0, 1]])
    R_allo = random_rotations(1, seed=3)[0]
    ray = np.linalg.solve(K, np.array([pixel[0], pixel[1], 1.0]))
    ray /= np.linalg.norm(ray)
    # The smallest rotation taking +z onto the ray (Rodrigues, an independent formula).
    axis = np.cross([0.0, 0.0, 1.0], ray)
    angle = math.atan2(np.linalg.norm(axis), ray[2])
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R_ray = np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew
    R_cam = torch.from_numpy(R_ray) @ R_allo
    t = 0.7 * ray
    centre = K @ t
    u, v = centre[0] / centre[2], centre[1] / centre[2]
    box = (u - 50.0, v - 50.0, u + 50.0, v + 50.0)  # a crop centred on the object
    K_crop = torch.from_numpy(crop_intrinsics(K, box, (64, 64)))[None]
    recovered = camera_to_allocentric(R_cam[None], K_crop, (64, 64))[0]
    torch.testing.assert_close(recovered, R_allo, atol=1e-9, rtol=0)
    if pixel != (320.0, 240.0):
        assert metrics.rotation_error_deg(R_cam.numpy(), R_allo.numpy()) > 3.0


def test_the_allocentric_network_turns_the_same_crop_with_its_viewing_ray():
    model = GlissandoNet(demo_like_config(rotation_frame="allocentric", rotation_repr="6d"))
    model.eval()
    image = torch.rand(1, 3, 32, 32).repeat(3, 1, 1, 1)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(3, 1, 1)
    K[1, 0, 2] += 30.0  # the same pixels cropped elsewhere in the image
    K[2, 1, 2] -= 25.0
    with torch.no_grad():
        out = model(image, K, category_id=torch.tensor([2, 2, 2]))
    allo = camera_to_allocentric(out.rotation, K, (32, 32))
    torch.testing.assert_close(allo[1], allo[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(allo[2], allo[0], atol=1e-5, rtol=0)
    assert metrics.rotation_error_deg(out.rotation[1].numpy(), out.rotation[0].numpy()) > 10.0
    torch.testing.assert_close(
        quaternion_to_matrix(out.quaternion), out.rotation, atol=1e-5, rtol=0
    )


# --- symmetry-aware rotation loss ----------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 5, 33])
def test_symmetry_aware_rotation_loss_matches_its_loop_twin(n):
    R_pred = random_rotations(n, seed=n).requires_grad_(True)
    R_gt = random_rotations(n, seed=n + 100)
    axis_only = torch.arange(n) % 2 == 0
    fast = symmetry_aware_rotation_loss(R_pred, R_gt, axis_only)
    slow = symmetry_aware_rotation_loss_naive(R_pred, R_gt, axis_only)
    torch.testing.assert_close(fast, slow)
    (g_fast,) = torch.autograd.grad(fast.sum(), R_pred)
    (g_slow,) = torch.autograd.grad(slow.sum(), R_pred)
    torch.testing.assert_close(g_fast, g_slow)


def test_symmetry_aware_rotation_loss_follows_the_metrics_rule():
    R_gt = random_rotations(6, seed=1)
    spin = torch.from_numpy(np.stack([rotation_y(a) for a in np.linspace(0.3, 2.5, 6)]))
    R_spun = R_gt @ spin  # the same rotations spun about the object's symmetry axis
    tilted = R_gt @ random_rotations(6, seed=2)
    category = ["bottle", "mug", "mug", "camera", "bowl", "can"]
    symmetric = torch.tensor([True, False, False, False, True, True])
    handle_visible = torch.tensor([True, False, True, True, True, True])
    axis_only = torch.as_tensor(rotation_symmetric(symmetric, category, handle_visible))
    assert axis_only.tolist() == [True, True, False, False, True, True]
    spun_loss = symmetry_aware_rotation_loss(R_spun, R_gt, axis_only)
    # What the metric ignores (spin of a rotation it compares by the axis), the loss ignores.
    assert spun_loss[axis_only].abs().max() < 1e-5
    assert bool((spun_loss[~axis_only] > 0.1).all())
    # For axis-compared rotations the loss is the chord of the metric's angle, 2 sin(angle / 2).
    angle = metrics.rotation_error_deg(tilted.numpy(), R_gt.numpy(), axis_only.numpy())
    loss = symmetry_aware_rotation_loss(tilted, R_gt, axis_only)
    expected = 2 * np.sin(np.radians(angle) / 2)
    np.testing.assert_allclose(loss[axis_only].numpy(), expected[axis_only.numpy()], atol=1e-6)


def test_the_axes_loss_needs_the_decoupled_form_and_replaces_the_rotation_part():
    with pytest.raises(ValueError, match="pose_form=decoupled"):
        LossConfig(rotation_loss="axes")
    with pytest.raises(ValueError, match="rotation_loss"):
        LossConfig(rotation_loss="geodesic", pose_form="decoupled")
    B = 4
    R_gt = random_rotations(B, seed=5).float()
    out = type(
        "Out",
        (),
        {
            "points": torch.zeros(B, 8, 3),
            "rotation": R_gt @ random_rotations(B, seed=6).float(),
            "translation": torch.tensor([[0.0, 0.0, 0.6]]).repeat(B, 1),
            "scale": torch.full((B,), 0.2),
            "mu": None,
            "logvar": None,
            "category_logits": None,
        },
    )()
    batch = {
        "points": torch.rand(B, 8, 3) - 0.5,
        "R": R_gt,
        "t": torch.tensor([[0.0, 0.1, 0.6]]).repeat(B, 1),
        "s": torch.full((B,), 0.2),
        "symmetric": torch.tensor([True, False, False, False]),
        "category": ["bottle", "mug", "camera", "laptop"],
        "handle_visible": torch.tensor([True, False, True, True]),
    }
    config = LossConfig(
        shape="none", pose_form="decoupled", rotation_loss="axes", w_rotation=3.0, w_pose=2.0
    )
    terms = glissando_loss(out, batch, config)
    axis_only = torch.tensor([True, True, False, False])
    expected = symmetry_aware_rotation_loss(out.rotation, R_gt, axis_only).mean()
    torch.testing.assert_close(terms["rotation"], expected)
    torch.testing.assert_close(terms["pose"], torch.tensor(0.1), atol=1e-5, rtol=0)
    total = 3.0 * terms["rotation"] + 2.0 * terms["pose"] + 10.0 * terms["scale"]
    torch.testing.assert_close(terms["loss"], total)
    # loss.symmetry=none: every rotation compared in full.
    plain = glissando_loss(out, batch, LossConfig(**{**vars(config), "symmetry": "none"}))
    full = symmetry_aware_rotation_loss(out.rotation, R_gt, torch.zeros(B, dtype=torch.bool))
    torch.testing.assert_close(plain["rotation"], full.mean())


# --- category-mean pose prior --------------------------------------------------------------------


def test_the_untrained_network_with_the_prior_predicts_the_category_means():
    model = GlissandoNet(demo_like_config(pose_prior=True)).eval()
    log_scale = torch.log(torch.tensor([0.1, 0.2, 0.3, 0.15, 0.4, 0.12]))
    params = torch.tensor([[0.01 * k, -0.02 * k, -1.5 + 0.1 * k] for k in range(6)])
    model.set_pose_prior(log_scale, params)
    image = torch.rand(4, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 41.0, 12.5], [0, 0, 1]]).repeat(4, 1, 1)
    ids = torch.tensor([1, 3, 5, 6])
    out = model(image, K, category_id=ids)
    torch.testing.assert_close(out.scale, log_scale[ids - 1].exp())
    torch.testing.assert_close(out.translation, decode_translation(params[ids - 1], K, (32, 32)))
    # The residual layers start at exactly zero but learn: one step moves the outputs.
    model.train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    out = model(image, K, category_id=ids)
    (out.scale.log().sum() + out.translation[:, 2].sum()).backward()
    optimizer.step()
    moved = model.eval()(image, K, category_id=ids)
    assert (moved.scale - log_scale[ids - 1].exp()).abs().min() > 1e-6
    assert (moved.translation[:, 2] - out.translation[:, 2].detach()).abs().min() > 1e-6


def test_without_a_scale_loss_the_size_stays_the_category_mean_while_the_pose_learns():
    """The demo's ``loss.w_scale: 0``: the zero-initialised scale residual gets no gradient, so
    after Adam steps the size is still exactly the prior's category mean."""
    torch.manual_seed(0)
    model = GlissandoNet(demo_like_config(pose_prior=True))
    log_scale = torch.log(torch.tensor([0.1, 0.2, 0.3, 0.15, 0.4, 0.12]))
    model.set_pose_prior(log_scale, torch.tensor([[0.0, 0.0, -1.5]] * 6))
    B = 4
    image = torch.rand(B, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 41.0, 12.5], [0, 0, 1]]).repeat(B, 1, 1)
    ids = torch.tensor([1, 3, 5, 6])
    batch = {
        "points": torch.rand(B, model.config.num_points, 3) - 0.5,
        "R": random_rotations(B, seed=9).float(),
        "t": torch.tensor([[0.05, -0.02, 0.7]]).repeat(B, 1),
        "s": torch.tensor([0.25, 0.1, 0.5, 0.3]),
        "symmetric": torch.tensor([True, False, False, False]),
        "category": ["bottle", "camera", "laptop", "mug"],
        "handle_visible": torch.ones(B, dtype=torch.bool),
    }
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    before = model(image, K, category_id=ids).translation.detach()
    for w_scale, moves in ((0.0, False), (1.0, True)):
        config = LossConfig(shape="none", pose_form="decoupled", w_scale=w_scale)
        for _ in range(3):
            optimizer.zero_grad()
            glissando_loss(model(image, K, category_id=ids), batch, config)["loss"].backward()
            optimizer.step()
        out = model(image, K, category_id=ids)
        assert (out.translation - before).abs().max() > 1e-4
        if moves:  # the same steps with the scale term do move the size
            assert (out.scale - log_scale[ids - 1].exp()).abs().max() > 1e-4
        else:
            torch.testing.assert_close(out.scale, log_scale[ids - 1].exp(), rtol=0, atol=0)


def test_the_prior_is_checked_and_saved_with_the_weights():
    with pytest.raises(UserError, match="pose_prior needs the category"):
        GlissandoConfig.tiny().replace(pose_prior=True)
    model = GlissandoNet(demo_like_config(pose_prior=True))
    with pytest.raises(ValueError, match=r"expected log_scale \(6,\)"):
        model.set_pose_prior(torch.zeros(5), torch.zeros(6, 3))
    with pytest.raises(ValueError, match="finite"):
        model.set_pose_prior(torch.full((6,), float("nan")), torch.zeros(6, 3))
    with pytest.raises(ValueError, match="no pose prior"):
        GlissandoNet(demo_like_config()).set_pose_prior(torch.zeros(6), torch.zeros(6, 3))
    model.set_pose_prior(torch.arange(6.0), torch.ones(6, 3))
    state = model.state_dict()
    assert torch.equal(state["pose_prior_log_scale"], torch.arange(6.0))
    fresh = GlissandoNet(demo_like_config(pose_prior=True))
    fresh.load_state_dict(state)
    assert torch.equal(fresh.pose_prior_translation, torch.ones(6, 3))


def test_fit_pose_prior_averages_log_scale_and_crop_translation_per_category():
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])
    samples = []
    for k, (cid, s, z) in enumerate([(1, 0.1, 0.5), (1, 0.4, 0.8), (2, 0.2, 0.6), (2, 0.2, 0.6)]):
        samples.append(
            {"category_id": cid, "s": s, "t": [0.01 * k, 0.0, z], "K_crop": K, "image_id": k}
        )
    log_scale, params = fit_pose_prior(samples, 2, (32, 32))
    torch.testing.assert_close(log_scale, torch.tensor([math.log(0.2), math.log(0.2)]))
    from glissando.model import encode_translation

    expected = encode_translation(
        torch.tensor([[0.0, 0, 0.5], [0.01, 0, 0.8]]), K.expand(2, 3, 3), (32, 32)
    ).mean(dim=0)
    torch.testing.assert_close(params[0], expected)
    with pytest.raises(UserError, match=r"category_id \[3\]"):
        fit_pose_prior(samples, 3, (32, 32))


# --- axis + spin bins ----------------------------------------------------------------------------


def test_axis_twist_round_trips_every_rotation_and_the_bins_decode_exactly():
    from glissando.model.heads import (
        axis_twist_from_rotation,
        decode_axis_twist,
        rotation_from_axis_twist,
        twist_bin_targets,
    )

    R = random_rotations(200, seed=11)
    axis, phi = axis_twist_from_rotation(R)
    torch.testing.assert_close(rotation_from_axis_twist(axis, phi), R)
    assert bool(((phi >= 0) & (phi < 2 * math.pi)).all())
    for bins in (1, 12, 36):
        index, offset = twist_bin_targets(phi, bins)
        assert bool(((offset >= -0.5) & (offset < 0.5)).all())
        logits = torch.nn.functional.one_hot(index, bins).double() * 4.0
        raw = torch.cat([axis * 3.0, logits, offset[:, None].expand(-1, bins)], dim=1)
        torch.testing.assert_close(decode_axis_twist(raw, bins).rotation, R)


# --- the axis as a classification (model.axis_bins) ----------------------------------------------


def nearest_axis_bin_naive(axis: torch.Tensor, bins: int) -> torch.Tensor:
    """Loop twin of `nearest_axis_bin`: the smallest angle, one axis and direction at a time."""
    from glissando.model.heads import axis_bin_directions

    directions = axis_bin_directions(bins, dtype=torch.float64)
    out = []
    for a in axis.double():
        angles = [math.acos(max(-1.0, min(1.0, float(a @ d)))) for d in directions]
        out.append(int(np.argmin(angles)))
    return torch.tensor(out)


@pytest.mark.parametrize("bins", [1, 8, 32, 100])
def test_axis_bin_directions_cover_the_sphere_and_the_nearest_matches_its_twin(bins):
    from glissando.model.heads import axis_bin_directions, nearest_axis_bin

    directions = axis_bin_directions(bins, dtype=torch.float64)
    assert directions.shape == (bins, 3)
    torch.testing.assert_close(directions.norm(dim=1), torch.ones(bins, dtype=torch.float64))
    assert float(directions[:, 1].max()) < 1.0  # never exactly upside down (+y)
    axis = torch.nn.functional.normalize(
        torch.randn(300, 3, generator=torch.Generator().manual_seed(bins), dtype=torch.float64),
        dim=1,
    )
    assert torch.equal(nearest_axis_bin(axis, bins), nearest_axis_bin_naive(axis, bins))
    if bins >= 32:
        # Even: no point of the sphere farther than ~30 deg from a direction at 32 bins.
        cos_nearest = (axis @ directions.T).max(dim=1).values
        assert math.degrees(math.acos(float(cos_nearest.min()))) < 30.0


@pytest.mark.parametrize("axis_bins", [1, 8, 32])
def test_the_classified_axis_decodes_exactly_from_its_bin_and_residual(axis_bins):
    from glissando.model.heads import (
        axis_bin_directions,
        axis_twist_from_rotation,
        decode_axis_twist,
        nearest_axis_bin,
        twist_bin_targets,
    )

    bins = 12
    R = random_rotations(50, seed=21)
    axis, phi = axis_twist_from_rotation(R)
    k = nearest_axis_bin(axis, axis_bins)
    residuals = torch.zeros(50, axis_bins, 3, dtype=torch.float64)
    residuals[torch.arange(50), k] = axis - axis_bin_directions(axis_bins, dtype=torch.float64)[k]
    axis_logits = torch.nn.functional.one_hot(k, axis_bins).double() * 3.0
    index, offset = twist_bin_targets(phi, bins)
    spin_logits = torch.nn.functional.one_hot(index, bins).double() * 4.0
    raw = torch.cat(
        [axis_logits, residuals.flatten(1), spin_logits, offset[:, None].expand(-1, bins)], dim=1
    )
    decoded = decode_axis_twist(raw, bins, axis_bins)
    torch.testing.assert_close(decoded.rotation, R)
    assert decoded.axis_logits.shape == (50, axis_bins)
    assert decoded.axis_residuals.shape == (50, axis_bins, 3)


def axis_bins_near_naive(axis: torch.Tensor, bins: int) -> torch.Tensor:
    """Loop twin of `axis_bins_near`: angle by angle, one axis and direction at a time."""
    from glissando.model.heads import axis_bin_directions

    directions = axis_bin_directions(bins, dtype=torch.float64)
    spacing = math.sqrt(4 * math.pi / bins)
    rows = []
    for a in axis.double():
        angles = [math.acos(max(-1.0, min(1.0, float(a @ d)))) for d in directions]
        nearest = int(np.argmin(angles))
        rows.append([k == nearest or angle <= spacing + 1e-12 for k, angle in enumerate(angles)])
    return torch.tensor(rows)


@pytest.mark.parametrize("bins", [1, 8, 32])
def test_the_directions_near_an_axis_match_their_twin(bins):
    from glissando.model.heads import axis_bins_near

    axis = torch.nn.functional.normalize(
        torch.randn(200, 3, generator=torch.Generator().manual_seed(bins), dtype=torch.float64),
        dim=1,
    )
    near = axis_bins_near(axis, bins)
    assert torch.equal(near, axis_bins_near_naive(axis, bins))
    assert bool(near.any(dim=1).all())


def test_the_axis_loss_trains_the_residuals_of_the_directions_near_the_axis_only():
    # Overlapping bins: every direction within one spacing of the true axis learns to point at
    # it (a neighbour the classifier picks by mistake still gives the axis); the others do not.
    from glissando.losses import axis_twist_loss
    from glissando.model.heads import axis_bins_near

    bins, twist = 32, 4
    R_gt = random_rotations(6, seed=31).float()
    residuals = torch.zeros(6, bins, 3, requires_grad=True)
    output = type("Output", (), {})()
    output.rotation = R_gt.clone()
    output.twist_logits, output.twist_offsets = torch.zeros(6, twist), torch.zeros(6, twist)
    output.axis_logits, output.axis_residuals = torch.zeros(6, bins), residuals
    output.head_to_camera = None
    axis_twist_loss(output, R_gt, torch.ones(6, dtype=torch.bool)).sum().backward()
    trained = residuals.grad.abs().sum(dim=-1) > 0
    assert torch.equal(trained, axis_bins_near(R_gt[:, :, 1], bins))
    assert int(trained.sum(dim=1).min()) >= 2  # a neighbour besides the nearest, at 32 bins


def test_the_untrained_axis_classifier_starts_upright_and_is_checked():
    model = GlissandoNet(
        demo_like_config(rotation_repr="axis_twist", axis_bins=32, rotation_frame="allocentric")
    )
    image = torch.rand(3, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(3, 1, 1)
    out = model(image, K, category_id=torch.tensor([1, 2, 3]))
    assert out.axis_logits.shape == (3, 32) and out.axis_residuals.shape == (3, 32, 3)
    up = out.rotation.detach()[:, :, 1]
    assert float((up - torch.tensor([0.0, -1.0, 0.0])).abs().max()) < 0.05
    with torch.device("meta"):  # as the weights loader first builds it, to check the shapes
        on_meta = GlissandoNet(demo_like_config(rotation_repr="axis_twist", axis_bins=32))
    assert {k: v.shape for k, v in on_meta.state_dict().items()} == {
        k: v.shape for k, v in GlissandoNet(on_meta.config).state_dict().items()
    }
    with pytest.raises(UserError, match="axis_bins classifies the axis of rotation_repr"):
        demo_like_config(axis_bins=32)
    with pytest.raises(UserError, match="axis_bins must be 0"):
        demo_like_config(rotation_repr="axis_twist", axis_bins=-1)
    assert (
        GlissandoNet(demo_like_config(rotation_repr="axis_twist"))(
            image, K, category_id=torch.tensor([1, 2, 3])
        ).axis_logits
        is None
    )


def test_the_spin_is_the_rotation_about_the_symmetry_axis():
    from glissando.model.heads import axis_twist_from_rotation

    R = random_rotations(5, seed=12)
    spins = np.array([0.4, 1.0, 2.0, 3.0, 5.5])
    spun = R @ torch.from_numpy(np.stack([rotation_y(a) for a in spins]))
    axis, phi = axis_twist_from_rotation(R)
    axis_spun, phi_spun = axis_twist_from_rotation(spun)
    torch.testing.assert_close(axis_spun, axis)
    # The spin grows by exactly the rotation about the object's own y axis.
    delta = torch.remainder(phi_spun - phi, 2 * math.pi).numpy()
    np.testing.assert_allclose(delta, np.remainder(spins, 2 * np.pi), atol=1e-9)


def test_the_axis_twist_model_starts_upright_and_its_loss_ignores_the_spin_of_symmetric_objects():
    model = GlissandoNet(
        demo_like_config(rotation_repr="axis_twist", twist_bins=8, rotation_frame="allocentric")
    )
    image = torch.rand(4, 3, 32, 32)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(4, 1, 1)
    out = model(image, K, category_id=torch.tensor([1, 2, 3, 6]))
    assert out.twist_logits.shape == (4, 8) and out.twist_offsets.shape == (4, 8)
    # Upright: canonical +y along the camera's up (-y), to the output layer's 1e-3 weights.
    up = out.rotation.detach()[:, :, 1]
    assert float((up - torch.tensor([0.0, -1.0, 0.0])).abs().max()) < 0.05
    R_gt = random_rotations(4, seed=13).float()
    batch = {
        "points": torch.rand(4, 8, 3) - 0.5,
        "R": R_gt,
        "t": out.translation.detach(),
        "s": out.scale.detach(),
        "symmetric": torch.tensor([True, False, False, False]),
        "category": ["bottle", "bowl", "camera", "mug"],
        "handle_visible": torch.tensor([True, True, True, False]),
        "category_id": torch.tensor([1, 2, 3, 6]),
    }
    # (bowl's flag is False here on purpose: only the rule's own inputs decide.)
    config = LossConfig(shape="none", pose_form="decoupled", rotation_loss="axes")
    terms = glissando_loss(out, batch, config)
    spun = dict(batch, R=R_gt @ torch.from_numpy(rotation_y(1.3)).float())
    terms_spun = glissando_loss(out, spun, config)
    from glissando.losses import axis_twist_loss

    per_object = axis_twist_loss(out, R_gt, torch.tensor([True, False, False, True]))
    per_object_spun = axis_twist_loss(out, spun["R"], torch.tensor([True, False, False, True]))
    # Bottle and hidden-handle mug: the spin does not change their loss; the camera's it does.
    torch.testing.assert_close(per_object_spun[[0, 3]], per_object[[0, 3]])
    assert float((per_object_spun[2] - per_object[2]).abs()) > 1e-4
    assert float(terms["rotation"]) > 0 and float(terms_spun["rotation"]) > 0
    with pytest.raises(ValueError, match="rotation_loss=axes"):
        glissando_loss(out, batch, LossConfig(shape="none", pose_form="decoupled"))


def test_the_image_pose_head_can_read_feature_1_and_the_source_is_checked():
    config = demo_like_config(pose_head="image", image_pose_source="feature1", image_pose_pool=4)
    model = GlissandoNet(config)
    # Feature 1 has 8c channels (c = unet_base_channels) pooled to 4 x 4.
    width = 8 * config.unet_base_channels * 4 * 4
    assert model.pose_heads.rotation[0][0].in_features == width
    assert model.scale_head.mlp[0][0].in_features == width
    image = torch.rand(2, 3, 32, 32, requires_grad=True)
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]).repeat(2, 1, 1)
    out = model(image, K, category_id=torch.tensor([1, 2]))
    (grad,) = torch.autograd.grad(out.quaternion.sum(), image)
    assert float(grad.abs().sum()) > 0
    with pytest.raises(UserError, match="image_pose_source must be one of"):
        demo_like_config(pose_head="image", image_pose_source="stem")
    with pytest.raises(UserError, match="read by pose_head='image' only"):
        demo_like_config(pose_head="decoder", image_pose_source="feature1")


def test_the_tensor_rule_equals_the_metrics_rule():
    from glissando.categories import rotation_symmetric_tensor

    rng = np.random.default_rng(0)
    names = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    category = [names[k] for k in rng.integers(0, 6, 50)]
    symmetric = torch.as_tensor([c in ("bottle", "bowl", "can") for c in category])
    visible = torch.as_tensor(rng.random(50) < 0.5)
    expected = rotation_symmetric(symmetric, category, visible)
    got = rotation_symmetric_tensor(symmetric, category, visible)
    assert got.dtype == torch.bool and got.tolist() == expected.tolist()
