"""Training smoke tests on a tiny generated dataset: learning, checkpoints, resume, bad samples,
non-finite loss detection and DDP with two CPU processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from _synth_fixture import tiny_data_root, tiny_overrides
from glissando.errors import UserError
from glissando.train import fit, load_config
from glissando.train.callbacks import EXIT_AFTER_STEP_CODE, EXIT_AFTER_STEP_ENV, read_metrics_csv
from glissando.weights import load_training_checkpoint

tiny_data = pytest.fixture(scope="module")(tiny_data_root)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SRC = Path(__file__).resolve().parents[1] / "src"


def _config(root, **extra):
    return load_config(CONFIGS / "demo.yaml", tiny_overrides(root, **extra))


def _cli(args: list[str], env_extra: dict | None = None, timeout: int = 300):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "glissando.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def _losses(run_dir: Path) -> list[tuple[int, float]]:
    return read_metrics_csv(run_dir / "metrics.csv")["train/loss"]


@pytest.mark.slow
def test_tiny_training_learns_and_writes_a_complete_run(tiny_data, tmp_path):
    # Overfit the tiny training split (same samples every epoch) with a few dozen steps.
    config = _config(
        tiny_data,
        **{
            "trainer.max_epochs": 8,
            "optim.lr": 3e-3,
            "trainer.checkpoint_every_n_steps": 5,
            "trainer.val_every_n_epochs": 4,
        },
    )
    run = tmp_path / "run"
    summary = fit(config, run)
    steps = summary["global_step"]
    assert steps >= 16 and summary["skipped_samples"] == 0
    losses = [v for _, v in _losses(run)]
    assert len(losses) == steps
    first, last = sum(losses[:4]) / 4, sum(losses[-4:]) / 4
    assert last < 0.7 * first, (first, last)
    # Resolved config saved and reloadable; every log the issue asks for is there.
    assert load_config(run / "config.yaml") == config
    curves = read_metrics_csv(run / "metrics.csv")
    for name in (
        "train/shape",
        "train/kld",
        "train/pose",
        "train/scale",
        "train/grad_norm",
        "lr",
        "val/chamfer_x1000",
        "val/acc_10deg10cm",
        "val/rot_under_10deg",
        # The learning curve on training crops, scored after each logging step.
        "train/rot_err_deg",
        "train/rot_err_median_deg",
    ):
        assert name in curves, name
    logged = [step for step, _ in curves["train/rot_err_deg"]]
    assert len(logged) >= 2 and all(0 <= v <= 180 for _, v in curves["train/rot_err_deg"])
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    # Checkpoints load without running code and hold the documented hyper-parameters.
    for name in ("last.ckpt", "best.ckpt"):
        state = torch.load(run / "checkpoints" / name, map_location="cpu", weights_only=True)
        assert set(state["hyper_parameters"]) == {"model", "categories", "train"}
        assert all(k.startswith("model.") for k in state["state_dict"])
    state = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["global_step"] == steps
    model, hparams = load_training_checkpoint(run / "checkpoints" / "last.ckpt")
    assert hparams["train"] == config and not model.training
    assert not list((run / "checkpoints").glob(".*tmp*"))  # atomic writes leave no temporaries
    assert json.loads((run / "summary.json").read_text())["global_step"] == steps


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_step_count_with_a_continuous_curve(tiny_data, tmp_path):
    run = tmp_path / "run"
    args = [
        "train",
        str(CONFIGS / "demo.yaml"),
        "--out",
        str(run),
        "--set",
        *tiny_overrides(
            tiny_data, **{"trainer.max_epochs": 2, "trainer.checkpoint_every_n_steps": 3}
        ),
    ]
    env = {"GLISSANDO_CACHE": os.environ["GLISSANDO_CACHE"]}
    killed = _cli(args, {**env, EXIT_AFTER_STEP_ENV: "5"})
    assert killed.returncode == EXIT_AFTER_STEP_CODE, killed.stderr[-3000:]
    state = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["global_step"] == 3  # the last checkpoint before the kill at step 5
    before = dict(_losses(run))
    assert max(before) >= 3  # the killed run logged past its checkpoint (steps 0, 1, 2)
    # Without --resume an existing run is refused; with it the run finishes.
    refused = _cli(args, env)
    assert refused.returncode == 2 and "--resume" in refused.stderr
    resumed = _cli(["train", "--resume", "--out", str(run)], env)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["resumed_from_step"] == 3
    # Same step count as an uninterrupted run: 2 epochs of the training split.
    config = load_config(run / "config.yaml")
    reference = fit(config, tmp_path / "reference")
    assert summary["global_step"] == reference["global_step"]
    steps = [s for s, _ in _losses(run)]
    assert steps == list(range(summary["global_step"]))  # one continuous curve, no duplicates
    # The rows before the checkpoint are the killed run's own (kept, not rewritten), and the
    # whole curve is the uninterrupted run's: the resumed run continues with the batches, the
    # VAE noise and the optimizer state the killed run would have used next.
    after = dict(_losses(run))
    fresh = dict(_losses(tmp_path / "reference"))
    for step in range(3):
        assert after[step] == before[step]
    assert sorted(after) == sorted(fresh)
    for step in sorted(fresh):
        assert after[step] == pytest.approx(fresh[step], rel=1e-4, abs=1e-5), step


@pytest.mark.slow
def test_corrupted_png_is_skipped_and_counted(tiny_data, tmp_path):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(tiny_data, root)
    # Truncate one colour image of the training split: reading it fails inside the loader.
    color = sorted((root / "CAMERA" / "train").rglob("*_color.png"))[0]
    color.write_bytes(color.read_bytes()[:200])
    config = _config(root, **{"trainer.max_epochs": 1, "data.val_split": "null"})
    summary = fit(config, tmp_path / "run")
    assert summary["skipped_samples"] >= 1
    assert summary["global_step"] >= 1
    skipped = read_metrics_csv(tmp_path / "run" / "metrics.csv")["train/skipped_samples"]
    assert skipped[-1][1] == summary["skipped_samples"]


@pytest.mark.slow
@pytest.mark.parametrize("checks", ["auto", "never"])
def test_non_finite_loss_stops_with_a_clear_message_and_keeps_the_last_good_checkpoint(
    tiny_data, tmp_path, monkeypatch, checks
):
    # "auto" on CPU: the step reads its loss; "never" (as on an accelerator): the first
    # non-finite step is recorded on the device and read at the next logging step.
    import glissando.losses as losses

    monkeypatch.setenv("GLISSANDO_VALUE_CHECKS", checks)

    real = losses.glissando_loss
    calls = {"n": 0}

    def poisoned(output, batch, config):
        terms = real(output, batch, config)
        calls["n"] += 1
        if calls["n"] == 4:  # the 4th training step
            terms["pose"] = terms["pose"] * float("nan")
            terms["loss"] = terms["loss"] + terms["pose"]
        return terms

    monkeypatch.setattr(losses, "glissando_loss", poisoned)
    config = _config(
        tiny_data,
        **{
            "trainer.max_epochs": 3,
            "data.val_split": "null",
            "trainer.checkpoint_every_n_steps": 2,
        },
    )
    run = tmp_path / "run"
    with pytest.raises(Exception, match="non-finite training loss at step 3") as info:
        fit(config, run)
    assert "pose=nan" in str(info.value) and "last good checkpoint" in str(info.value)
    state = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["global_step"] == 2


def test_resume_without_a_checkpoint_and_bad_batch_split_are_user_errors(tiny_data, tmp_path):
    config = _config(tiny_data)
    with pytest.raises(UserError, match="no checkpoint"):
        fit(config, tmp_path / "nothing", resume=True)
    config = _config(tiny_data, **{"trainer.devices": 3, "trainer.batch_size": 4})
    with pytest.raises(UserError, match="divisible by devices x num_nodes = 3"):
        fit(config, tmp_path / "run")


def _loss_on_first_samples(checkpoint: Path, count: int = 8) -> float:
    """Training-mode loss of a checkpoint's model on the first ``count`` training samples."""
    from glissando.data.schema import collate
    from glissando.losses import LossConfig, glissando_loss
    from glissando.train.data import build_dataset
    from glissando.train.module import training_forward

    model, hparams = load_training_checkpoint(checkpoint)
    config = hparams["train"]
    # targets: what the training loss reads besides the sample (the NOCS maps of nocs_head).
    data = build_dataset(config["data"], "camera_train", model.config, training=False, targets=True)
    batch = collate([data[i] for i in range(count)])
    model.train()
    with torch.no_grad():
        out = training_forward(model, batch)
        return float(glissando_loss(out, batch, LossConfig(**config["loss"]))["loss"])


@pytest.mark.slow
def test_ddp_two_cpu_processes_match_one_process_with_the_same_global_batch(tiny_data, tmp_path):
    # No point encoder: the VAE's sampling noise is the only randomness that depends on how the
    # batch is split across processes; without it one step must agree to float precision. Plain
    # SGD: Adam's first step is ~lr * sign(gradient), which turns rounding-level gradient
    # differences of near-zero entries into lr-sized weight differences.
    common = tiny_overrides(
        tiny_data,
        **{
            "trainer.max_steps": 1,
            "trainer.max_epochs": 1,
            "trainer.batch_size": 8,
            "data.val_split": "null",
            "model.point_encoder": "false",
            "loss.w_kld": 0.0,
            "loss.shape": "chamfer",
            "optim.optimizer": "sgd",
            "optim.lr": 1e-3,
        },
    )
    env = {"GLISSANDO_CACHE": os.environ["GLISSANDO_CACHE"], "OMP_NUM_THREADS": "1"}
    # Order of the global batch must not depend on the split: no shuffling for this check.
    fit(load_config(CONFIGS / "demo.yaml", [*common, "data.shuffle=false"]), tmp_path / "one")
    two = _cli(
        [
            "train",
            str(CONFIGS / "demo.yaml"),
            "--out",
            str(tmp_path / "two"),
            "--devices",
            "2",
            "--strategy",
            "ddp",
            "--set",
            *common,
            "data.shuffle=false",
        ],
        env,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    loss_one = _loss_on_first_samples(tmp_path / "one" / "checkpoints" / "last.ckpt")
    loss_two = _loss_on_first_samples(tmp_path / "two" / "checkpoints" / "last.ckpt")
    assert loss_one == pytest.approx(loss_two, abs=1e-5, rel=1e-5)
    # And the step did change the weights (the comparison is not between two untouched models).
    state = torch.load(tmp_path / "two" / "checkpoints" / "last.ckpt", weights_only=True)
    assert state["global_step"] == 1
    first_loss = read_metrics_csv(tmp_path / "one" / "metrics.csv")["train/loss"][0][1]
    assert abs(first_loss - loss_one) > 1e-3, (first_loss, loss_one)


class _EpochRecorder:
    """A dataset that returns (epoch, index): what a seeded augmentation would depend on."""

    def __init__(self, size: int):
        self.size, self.epoch = size, 0

    def __len__(self) -> int:
        return self.size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, index: int):
        return (self.epoch, index)


def test_training_loader_changes_the_augmentation_epoch_in_persistent_workers():
    from glissando.data.schema import SkipBadSamples
    from glissando.train.data import EpochSampler, EpochTaggedDataset

    inner = _EpochRecorder(6)
    dataset = EpochTaggedDataset(
        SkipBadSamples(torch.utils.data.ConcatDataset([torch.utils.data.Subset(inner, range(6))]))
    )
    sampler = EpochSampler(6, shuffle=True, seed=3, tag_epoch=True)
    loader = torch.utils.data.DataLoader(
        dataset, sampler=sampler, batch_size=None, num_workers=1, persistent_workers=True
    )
    seen = {}
    for epoch in range(3):
        sampler.set_epoch(epoch)
        got = list(loader)
        # Every sample is fetched with the current epoch, by the same (persistent) worker.
        assert {e for e, _ in got} == {epoch}
        assert sorted(i for _, i in got) == list(range(6))
        seen[epoch] = [i for _, i in got]
    assert seen[0] != seen[1] or seen[1] != seen[2]  # shuffled per epoch, as before
    # Untagged (validation) loaders keep plain indices.
    assert list(EpochSampler(4, shuffle=False, seed=0)) == [0, 1, 2, 3]


def test_training_and_validation_pass_the_category_to_models_that_take_it():
    """``model.category_input``: `training_forward` and `category_input_of` hand the batch's
    ``category_id`` to the network (which refuses to run without it), and nothing otherwise."""
    from glissando.model import GlissandoConfig, GlissandoNet
    from glissando.train.module import category_input_of, training_forward

    config = GlissandoConfig.tiny().replace(
        num_categories=3, category_templates=True, category_input=True
    )
    torch.manual_seed(0)
    model = GlissandoNet(config).eval()  # eval: z = mu, no sampling noise between the calls
    b, (h, w) = 2, config.image_size
    K = torch.tensor([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]]).expand(b, 3, 3)
    batch = {
        "image": torch.rand(b, 3, h, w),
        "K_crop": K.contiguous(),
        "points": torch.rand(b, config.num_points, 3) - 0.5,
        "R": torch.eye(3).expand(b, 3, 3).contiguous(),
        "t": torch.tensor([[0.0, 0.0, 0.6]] * b),
        "s": torch.tensor([0.2] * b),
        "category_id": torch.tensor([3, 1]),
    }
    assert torch.equal(category_input_of(model, batch), batch["category_id"])
    out = training_forward(model, batch)
    with torch.no_grad():
        model.category_templates.normal_()
    moved = training_forward(model, batch).points - out.points
    # The given categories' templates were added: 3 for the first object, 1 for the second.
    torch.testing.assert_close(moved[0], model.category_templates[2], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(moved[1], model.category_templates[0], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="category_id"):
        training_forward(model, {k: v for k, v in batch.items() if k != "category_id"})
    plain = GlissandoNet(config.replace(category_input=False))
    assert category_input_of(plain, batch) is None


class _FailsAt:
    """Map dataset of ``{"value": tensor}`` samples whose index ``bad`` raises SampleError."""

    def __init__(self, size: int, bad: int):
        self.size, self.bad = size, bad

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int):
        from glissando.data.schema import SampleError

        if index == self.bad:
            raise SampleError(f"sample {index}: unreadable")
        return {"value": torch.tensor(float(index))}


def test_training_loader_over_a_subset_reaches_every_epoch_and_skips_bad_samples():
    """``data.max_train_samples`` makes a torch Subset, which has ``__getitems__``: the wrappers
    must not forward it, or the DataLoader fetches epoch-tagged keys from the Subset itself
    (IndexError at the first batch of epoch 1) and bad samples escape SkipBadSamples."""
    from glissando.data.registry import subset
    from glissando.data.schema import SkipBadSamples, skip_bad_collate
    from glissando.train.data import EpochSampler, EpochTaggedDataset

    inner = subset(_FailsAt(10, bad=3), 6, seed=0)
    assert isinstance(inner, torch.utils.data.Subset) and 3 in inner.indices
    dataset = EpochTaggedDataset(SkipBadSamples(inner))
    assert not hasattr(dataset, "__getitems__")
    sampler = EpochSampler(len(dataset), shuffle=True, seed=1, tag_epoch=True)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=2, sampler=sampler, collate_fn=skip_bad_collate
    )
    for epoch in range(3):
        sampler.set_epoch(epoch)
        values, skipped = [], []
        for batch in loader:
            if batch is not None:
                values += batch["value"].tolist()
            skipped += (batch or {}).get("skipped") or []
        assert sorted(values) == sorted(float(i) for i in inner.indices if i != 3)
        assert len(skipped) == 1 and "unreadable" in str(skipped[0])


@pytest.mark.slow
def test_training_with_max_train_samples_runs_several_epochs(tiny_data, tmp_path):
    config = _config(
        tiny_data,
        **{
            "data.max_train_samples": 6,
            "trainer.max_epochs": 3,
            "trainer.val_every_n_epochs": 3,
            "trainer.checkpoint_every_n_steps": 100,
        },
    )
    summary = fit(config, tmp_path / "run")
    # 6 samples, batch 4, the last partial batch dropped when shuffling: 1 step per epoch.
    assert summary["global_step"] == 3, summary
    assert summary["skipped_samples"] == 0
