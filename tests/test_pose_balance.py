"""``data.pose_balance``: rare poses drawn as often as common ones, category shares unchanged."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from _synth_fixture import tiny_data_root, tiny_overrides
from glissando.data.schema import SkipBadSamples
from glissando.errors import UserError
from glissando.train import load_config
from glissando.train.data import (
    EpochSampler,
    GlissandoDataModule,
    build_dataset,
    pose_balance_weights,
    sample_rotations,
)

tiny_data = pytest.fixture(scope="module")(tiny_data_root)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _rotation_with_axis(axis: np.ndarray, spin: float) -> np.ndarray:
    """A rotation whose second column (the canonical +y, rotated) is ``axis``."""
    y = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    x, z = math.cos(spin) * x + math.sin(spin) * z, -math.sin(spin) * x + math.cos(spin) * z
    return np.stack([x, y, z], axis=1)


def _bottles_and_mugs(rng, standing: int, lying: int, mugs: int):
    """Standing axes within ~10 deg of the camera's -y, lying ones horizontal in any direction."""
    rotations, categories, is_lying = [], [], []
    for k in range(standing + lying + mugs):
        if k < standing or k >= standing + lying:
            axis = np.array([0.0, -1.0, 0.0]) + 0.1 * rng.normal(size=3)
        else:
            yaw = rng.uniform(0, 2 * math.pi)
            axis = np.array([math.cos(yaw), 0.05 * rng.normal(), math.sin(yaw)])
        rotations.append(_rotation_with_axis(axis, rng.uniform(0, 2 * math.pi)))
        categories.append("mug" if k >= standing + lying else "bottle")
        is_lying.append(standing <= k < standing + lying)
    return np.stack(rotations), categories, np.array(is_lying)


def _slow_weights(rotations, categories, bandwidth_deg, max_ratio):
    """The definition, one sample at a time: inverse mean kernel to the category's axes,
    capped at max_ratio x the median, scaled to the category's count."""
    kappa = 1.0 / math.radians(bandwidth_deg) ** 2
    weights = [0.0] * len(categories)
    for category in set(categories):
        members = [i for i, c in enumerate(categories) if c == category]
        raw = {}
        for i in members:
            a = rotations[i][:, 1] / np.linalg.norm(rotations[i][:, 1])
            total = 0.0
            for j in members:
                b = rotations[j][:, 1] / np.linalg.norm(rotations[j][:, 1])
                total += math.exp(kappa * (float(a @ b) - 1.0))
            raw[i] = len(members) / total
        cap = max_ratio * float(np.median(list(raw.values())))
        capped = {i: min(w, cap) for i, w in raw.items()}
        norm = sum(capped.values())
        for i in members:
            weights[i] = capped[i] * len(members) / norm
    return np.array(weights)


@pytest.mark.parametrize("sizes", [(3, 1, 2), (40, 5, 11), (90, 10, 50)])
@pytest.mark.parametrize("bandwidth_deg, max_ratio", [(20.0, 10.0), (35.0, 2.0)])
def test_pose_balance_weights_match_their_definition(sizes, bandwidth_deg, max_ratio):
    rotations, categories, _ = _bottles_and_mugs(np.random.default_rng(sum(sizes)), *sizes)
    fast = pose_balance_weights(rotations, categories, bandwidth_deg, max_ratio).numpy()
    slow = _slow_weights(rotations, categories, bandwidth_deg, max_ratio)
    np.testing.assert_allclose(fast, slow, rtol=1e-9)


def test_rare_lying_poses_are_drawn_far_more_often_and_category_shares_stay():
    rotations, categories, lying = _bottles_and_mugs(np.random.default_rng(0), 90, 10, 50)
    weights = pose_balance_weights(rotations, categories).numpy()
    names = np.array(categories)
    # Each category keeps its share of the draws ...
    assert weights[names == "bottle"].sum() == pytest.approx(100.0)
    assert weights[names == "mug"].sum() == pytest.approx(50.0)
    # ... while the lying tenth of the bottles gets well over a third of the bottles' draws.
    assert weights[lying].sum() / weights[names == "bottle"].sum() > 0.35
    # One unique pose is capped at 10x its category's median.
    odd = rotations.copy()
    odd[-1] = _rotation_with_axis(np.array([1.0, 0.0, 0.0]), 0.0)
    capped = pose_balance_weights(odd, categories).numpy()
    mugs = capped[names == "mug"]
    assert mugs.max() <= 10.0 * np.median(mugs) * (1 + 1e-9)


def test_pose_balance_weights_reject_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3, 3\)"):
        pose_balance_weights(np.zeros((4, 3)), ["a"] * 4)
    with pytest.raises(ValueError, match="3 categories for 4 rotations"):
        pose_balance_weights(np.tile(np.eye(3), (4, 1, 1)), ["a"] * 3)
    with pytest.raises(ValueError, match="bandwidth_deg > 0"):
        pose_balance_weights(np.tile(np.eye(3), (4, 1, 1)), ["a"] * 4, bandwidth_deg=0)


def test_weighted_epoch_sampler_is_seeded_per_epoch_and_resumes_mid_epoch():
    weights = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0, 20.0])
    sampler = EpochSampler(6, shuffle=True, seed=7, weights=weights)
    first = list(sampler)
    assert len(first) == len(sampler) == 6
    assert 4 not in first  # weight 0: never drawn
    assert first == list(EpochSampler(6, shuffle=True, seed=7, weights=weights))
    sampler.set_epoch(1)
    second = list(sampler)
    assert second != first
    # A run resumed after 2 samples of epoch 1 sees exactly the rest of that epoch.
    resumed = EpochSampler(6, shuffle=True, seed=7, weights=weights)
    resumed.set_epoch(1)
    resumed.skip(1, 2)
    assert list(resumed) == second[2:]
    # Draws follow the weights: index 5 takes ~20/24 of many draws.
    many = EpochSampler(6000, shuffle=True, seed=0, weights=weights.repeat(1000))
    share = np.mean([i % 6 == 5 for i in many])
    assert share == pytest.approx(20 / 24, abs=0.03)


def test_weighted_epoch_sampler_rejects_what_it_cannot_honour():
    with pytest.raises(ValueError, match="shuffle=True"):
        EpochSampler(3, shuffle=False, seed=0, weights=torch.ones(3))
    with pytest.raises(ValueError, match=r"must be \(3,\) and >= 0"):
        EpochSampler(3, shuffle=True, seed=0, weights=torch.ones(4))
    with pytest.raises(ValueError, match=r"must be \(3,\) and >= 0"):
        EpochSampler(3, shuffle=True, seed=0, weights=torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="sum to zero"):
        EpochSampler(3, shuffle=True, seed=0, weights=torch.zeros(3))


class _Indexed(torch.utils.data.Dataset):
    """A dataset with an index of rotations: rotation ``i`` is a spin of ``i`` radians."""

    def __init__(self, n: int, category: str):
        self.n, self.category = n, category

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"i": i}

    def sample_rotations(self):
        rotations = [
            _rotation_with_axis(np.array([0.0, 1.0, 0.0]), float(i)) for i in range(self.n)
        ]
        return np.stack(rotations), [self.category] * self.n


def test_sample_rotations_follow_concat_subset_and_skip_wrappers():
    parts = torch.utils.data.ConcatDataset([_Indexed(3, "a"), _Indexed(4, "b")])
    dataset = SkipBadSamples(torch.utils.data.Subset(parts, [6, 0, 4]))
    rotations, categories = sample_rotations(dataset)
    assert categories == ["b", "a", "b"]
    expected = [_rotation_with_axis(np.array([0.0, 1.0, 0.0]), s) for s in (3.0, 0.0, 1.0)]
    np.testing.assert_allclose(rotations, np.stack(expected))

    class NoIndex(torch.utils.data.Dataset):
        def __len__(self):
            return 1

    with pytest.raises(UserError, match=r"data\.pose_balance: the NoIndex .* no index"):
        sample_rotations(SkipBadSamples(NoIndex()))


def test_nocs_index_rotations_are_the_samples_rotations(tiny_data):
    config = load_config(CONFIGS / "demo.yaml", tiny_overrides(tiny_data))
    from glissando.train.config import model_config_from

    dataset = build_dataset(
        config["data"], "camera_train", model_config_from(config["model"]), training=False
    )
    rotations, categories = dataset.sample_rotations()
    assert len(rotations) == len(dataset) > 0
    for i in (0, len(dataset) - 1):
        sample = dataset[i]
        np.testing.assert_allclose(rotations[i], np.asarray(sample["R"]), atol=1e-5)
        assert categories[i] == sample["category"]


def test_data_module_draws_by_pose_when_asked_and_config_checks(tiny_data):
    from glissando.train.config import model_config_from

    def module(*extra):
        config = load_config(CONFIGS / "demo.yaml", tiny_overrides(tiny_data) + list(extra))
        data = GlissandoDataModule(config, model_config_from(config["model"]))
        data.setup("fit")
        return data.train_dataloader().sampler

    assert module().weights is None
    weighted = module("data.pose_balance=true").weights
    assert weighted is not None and len(weighted) == len(module())
    with pytest.raises(UserError, match="data.pose_balance .* needs data.shuffle: true"):
        module("data.pose_balance=true", "data.shuffle=false")
    with pytest.raises(UserError, match="data.pose_balance must be true or false"):
        module("data.pose_balance=3")
