"""The training step as a GPU runs it, checked on CPU: the device (torch) EMD auction, the paper
config under ``precision: bf16-mixed`` with every loss term in float32, and no host
synchronisation in the model's forward, the losses and the backward pass."""

from __future__ import annotations

import contextlib
import importlib
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from _sync_guard import HostSyncError, forbid_host_sync
from _tiny_model import POSE_OPTIONS
from glissando import losses
from glissando.geometry import quaternion_to_matrix
from glissando.losses import LossConfig, glissando_loss
from glissando.model import GlissandoConfig, GlissandoNet, GlissandoOutput
from glissando.ops import (
    VALUE_CHECKS_ENV,
    build_point_hierarchy,
    value_check_mode,
    value_checks,
    value_checks_enabled,
)
from glissando.train.config import load_config, model_config_from
from glissando.train.module import GlissandoLightningModule, training_forward

emd_module = importlib.import_module("glissando.ops.emd")  # the package attribute is the function
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
LOW_PRECISION = (torch.bfloat16, torch.float16)
NOCS_CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


class _LowPrecisionOps(TorchDispatchMode):
    """Records every op whose output is bfloat16 / float16."""

    def __init__(self):
        super().__init__()
        self.ops: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for value in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(value, torch.Tensor) and value.dtype in LOW_PRECISION:
                self.ops.append(str(func))
        return out


def _random_rotation(b: int, g: torch.Generator) -> torch.Tensor:
    return quaternion_to_matrix(
        torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=1)
    )


def _training_batch(config: GlissandoConfig, b: int, seed: int = 0) -> dict:
    """A collated training batch as the loaders make it (hierarchy built as in the workers)."""
    g = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    K = torch.tensor([[1.2 * w, 0.0, (w - 1) / 2], [0.0, 1.2 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    points = torch.rand(b, config.num_points, 3, generator=g) - 0.5
    hierarchy = build_point_hierarchy(points, **config.hierarchy_spec())
    batch = {
        "image": torch.rand(b, 3, h, w, generator=g),
        "K_crop": K.expand(b, 3, 3).clone(),
        "points": points,
        "R": _random_rotation(b, g),
        "t": torch.stack(
            [torch.zeros(b), torch.zeros(b), 0.5 + 0.3 * torch.rand(b, generator=g)], 1
        ),
        "s": 0.15 + 0.1 * torch.rand(b, generator=g),
        "symmetric": torch.arange(b) % 2 == 0,
        "category_id": torch.arange(b) % 6 + 1,
        # As a collated batch has them (docs/internals.md): the rotation error's symmetry rule.
        "category": [NOCS_CATEGORIES[k % 6] for k in range(b)],
        "handle_visible": torch.ones(b, dtype=torch.bool),
        "hierarchy": {k: [torch.as_tensor(v) for v in hierarchy[k]] for k in ("fps", "group")},
    }
    return batch


# ------------------------------------------------------------------------------------------------
# every loss term in float32 under autocast


def _random_output(b: int, n: int, seed: int, dtype) -> GlissandoOutput:
    g = torch.Generator().manual_seed(seed)
    return GlissandoOutput(
        points=(torch.rand(b, n, 3, generator=g) - 0.5).to(dtype),
        quaternion=torch.zeros(b, 4),
        rotation=_random_rotation(b, g).to(dtype),
        translation=torch.randn(b, 3, generator=g).to(dtype),
        scale=(0.5 + torch.rand(b, generator=g)).to(dtype),
        mu=torch.randn(b, 16, generator=g).to(dtype),
        logvar=torch.randn(b, 16, generator=g).to(dtype),
        category_logits=torch.randn(b, 6, generator=g).to(dtype),
    )


@pytest.mark.parametrize("shape", ["emd", "chamfer"])
@pytest.mark.parametrize("pose_form", ["coupled", "decoupled"])
def test_every_loss_term_is_computed_in_float32_under_autocast(shape, pose_form):
    # Autocast runs matmul / bmm / baddbmm in bf16 whatever their inputs' dtype; the loss must
    # turn it off, or its pose term (posed points) and the Chamfer candidates lose ~3 digits.
    config = LossConfig(shape=shape, pose_form=pose_form, w_category=1.0, emd_cpu_path="torch")
    g = torch.Generator().manual_seed(1)
    batch = {
        "points": torch.rand(3, 96, 3, generator=g) - 0.5,
        "R": _random_rotation(3, g),
        "t": torch.randn(3, 3, generator=g),
        "s": 0.5 + torch.rand(3, generator=g),
        "symmetric": torch.tensor([True, False, True]),
        "category_id": torch.tensor([1, 4, 6]),
    }
    output = _random_output(3, 96, seed=2, dtype=torch.bfloat16)  # a bf16 network's outputs
    reference = glissando_loss(output, batch, config)  # no autocast: float32 throughout
    recorder = _LowPrecisionOps()
    with torch.autocast("cpu", dtype=torch.bfloat16), recorder:
        terms = glissando_loss(output, batch, config)
    assert recorder.ops == [], f"loss ops computed in bf16: {sorted(set(recorder.ops))}"
    for name, value in terms.items():
        assert value.dtype == torch.float32, name
        torch.testing.assert_close(value, reference[name], rtol=1e-6, atol=0, msg=name)


@pytest.mark.slow
def test_paper_training_step_under_bf16_mixed(monkeypatch):
    # The whole Lightning training step of configs/nocs.yaml (the paper config) under
    # trainer.precision=bf16-mixed: the network runs in bf16, every loss term (the distances
    # included) in float32, the losses are finite and the optimizer step changes the weights to
    # finite values. The EMD assignment is the default CPU one: the torch auction needs
    # thousands of Jacobi rounds on an untrained network's output at N=2048 (~7 minutes on
    # this CPU; docs/ops.md); its own tests are in test_ops_emd.py.
    import lightning.pytorch as pl

    config = load_config(
        CONFIGS / "nocs.yaml", ["trainer.precision=bf16-mixed", "trainer.batch_size=2"]
    )
    model_config = model_config_from(config["model"])
    assert model_config == GlissandoConfig.paper().replace(input_masked=True)
    hparams = {"model": model_config.to_dict(), "categories": NOCS_CATEGORIES, "train": config}
    module = GlissandoLightningModule(**hparams)
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    seen = {}
    original_loss = losses.glissando_loss

    def checked_loss(output, batch, loss_config):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["autocast_dtype"] = torch.get_autocast_dtype("cpu")
        seen["points_dtype"] = output.points.dtype
        recorder = _LowPrecisionOps()
        with recorder:
            terms = original_loss(output, batch, loss_config)
        seen["low_precision_ops"] = recorder.ops
        with torch.autocast("cpu", enabled=False):
            seen["float32_terms"] = original_loss(output, batch, loss_config)
        seen["terms"] = {k: v.detach() for k, v in terms.items()}
        return terms

    monkeypatch.setattr(losses, "glissando_loss", checked_loss)
    batch = _training_batch(model_config, b=2)
    loader = torch.utils.data.DataLoader([batch], batch_size=None)
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        precision="bf16-mixed",
        max_epochs=1,
        max_steps=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
    )
    trainer.fit(module, train_dataloaders=loader)
    assert trainer.global_step == 1
    assert seen["autocast"] and seen["autocast_dtype"] == torch.bfloat16
    assert seen["points_dtype"] == torch.bfloat16  # the network really ran in bf16
    assert seen["low_precision_ops"] == [], sorted(set(seen["low_precision_ops"]))
    for name, value in seen["terms"].items():
        assert value.dtype == torch.float32 and bool(torch.isfinite(value)), name
        torch.testing.assert_close(value, seen["float32_terms"][name], rtol=1e-6, atol=0)
    assert seen["terms"]["shape"] > 0 and seen["terms"]["kld"] > 0
    changed = 0
    for name, param in module.named_parameters():
        assert param.dtype == torch.float32 and bool(torch.isfinite(param).all()), name
        changed += not torch.equal(param.detach(), before[name])
    assert changed > 0.9 * len(before)


# ------------------------------------------------------------------------------------------------
# no host synchronisation


@contextlib.contextmanager
def sync_free_except_emd(monkeypatch):
    """Value checks as on a GPU and every host sync an error, except inside the EMD assignment
    solver (iterative, it stops on the data: it syncs by design). The Chamfer search takes the
    path GPU tensors take (the top-4 search): the compiled loop for CPU tensors reads them as
    numpy arrays, which on a CPU is no synchronisation and never runs on a GPU."""
    from glissando.ops import nearest_cpu

    monkeypatch.setattr(nearest_cpu, "available", lambda: False)
    with value_checks("never"), forbid_host_sync() as guard:
        solver = emd_module.emd_assignment

        def assignment_allowed_to_sync(*args, **kwargs):
            with guard.allow():
                return solver(*args, **kwargs)

        monkeypatch.setattr(emd_module, "emd_assignment", assignment_allowed_to_sync)
        yield guard


def _assert_step_has_no_host_sync(model, batch, loss_config, monkeypatch):
    """Forward, loss and backward under the guard, with the value checks as on a GPU; only the
    EMD assignment solver (iterative, stops on the data: it syncs by design) may sync."""
    with sync_free_except_emd(monkeypatch):
        output = training_forward(model, batch)
        terms = glissando_loss(output, batch, loss_config)
        terms["loss"].backward()
    return terms


@pytest.mark.slow
def test_paper_training_step_has_no_host_sync(monkeypatch):
    torch.manual_seed(0)
    config = GlissandoConfig.paper()
    model = GlissandoNet(config).train()
    batch = _training_batch(config, b=2)
    # The EMD assignment may sync (its default CPU solver here: the torch one is tested above).
    terms = _assert_step_has_no_host_sync(model, batch, LossConfig(), monkeypatch)
    assert all(bool(torch.isfinite(v)) for v in terms.values())
    assert all(p.grad is not None for p in model.point_encoder.parameters())


@pytest.mark.parametrize("shape", ["emd", "chamfer"])
def test_training_step_with_every_option_has_no_host_sync(shape, monkeypatch):
    # The category head, input and templates, the decoupled pose form and the category term.
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(
        num_categories=6, category_input=True, category_to_decoder=True, category_templates=True
    )
    model = GlissandoNet(config).train()
    batch = _training_batch(config, b=3)
    loss_config = LossConfig(
        shape=shape, pose_form="decoupled", w_category=1.0, emd_cpu_path="torch"
    )
    _assert_step_has_no_host_sync(model, batch, loss_config, monkeypatch)


def test_the_guard_catches_the_checks_it_replaces(monkeypatch):
    # With the value checks on (mode "auto" on CPU tensors: as before), the same step syncs:
    # the guard sees the hierarchy / finite checks; and each kind of sync is caught.
    config = GlissandoConfig.tiny()
    model = GlissandoNet(config).train()
    batch = _training_batch(config, b=2)
    with pytest.raises(HostSyncError), forbid_host_sync():
        training_forward(model, batch)
    x = torch.randn(8)
    for sync in (
        lambda: bool(x.sum() > 0),
        lambda: x.max().item(),
        lambda: int(x.argmax()),
        lambda: x.tolist(),
        lambda: x.numpy(),
        lambda: x.to("cpu"),
        lambda: x[x > 0],
        lambda: x.nonzero(),
        lambda: torch.unique(x),
    ):
        with pytest.raises(HostSyncError), forbid_host_sync():
            sync()
    with forbid_host_sync() as guard:
        y = (x * 2).sum(0)  # no sync
        with guard.allow():
            assert y.item() == pytest.approx(2 * float(x.sum()))


# ------------------------------------------------------------------------------------------------
# the value-check switch


def test_value_check_modes_and_the_environment(monkeypatch):
    cpu, meta = torch.zeros(1), torch.zeros(1, device="meta")
    monkeypatch.delenv(VALUE_CHECKS_ENV, raising=False)
    assert value_check_mode() == "auto"
    assert value_checks_enabled(cpu) and not value_checks_enabled(meta)  # meta: not a CPU
    with value_checks("always"):
        assert value_checks_enabled(cpu) and value_checks_enabled(meta)
        with value_checks("never"):
            assert not value_checks_enabled(cpu)
        assert value_check_mode() == "always"
    monkeypatch.setenv(VALUE_CHECKS_ENV, "always")
    assert value_checks_enabled(meta)
    monkeypatch.setenv(VALUE_CHECKS_ENV, "sometimes")
    with pytest.raises(ValueError, match=r"GLISSANDO_VALUE_CHECKS must be one of"):
        value_checks_enabled(cpu)
    with pytest.raises(ValueError, match=r"value_checks mode must be one of"):
        with value_checks("off"):
            pass


def test_value_checks_still_reject_bad_values_on_cpu():
    config = GlissandoConfig.tiny().replace(num_categories=6, category_input=True)
    model = GlissandoNet(config).train()
    batch = _training_batch(config, b=2)
    bad = {k: list(v) for k, v in batch["hierarchy"].items()}
    bad["group"][1] = bad["group"][1].clone()
    bad["group"][1][0, 0, 0] = 10_000
    with pytest.raises(ValueError, match=r"hierarchy group\[1\] indexes outside"):
        training_forward(model, {**batch, "hierarchy": bad})
    with pytest.raises(ValueError, match=r"category_id must be in 1\.\.6"):
        training_forward(model, {**batch, "category_id": torch.tensor([0, 7])})
    nan_points = batch["points"].clone()
    nan_points[0, 0, 0] = float("nan")
    output = _random_output(2, config.num_points, seed=3, dtype=torch.float32)
    with pytest.raises(ValueError, match=r"non-finite"):
        glissando_loss(output, {**batch, "points": nan_points}, LossConfig(shape="chamfer"))


def _lightning_module(config: GlissandoConfig, loss_config: LossConfig):
    import dataclasses

    return GlissandoLightningModule(
        model=config.to_dict(), categories=[], train={"loss": dataclasses.asdict(loss_config)}
    ).train()


# Called without a Trainer, self.log() warns and logs nothing (the Trainer's logging reads the
# values every log_every_n_steps steps, outside the step).
NO_TRAINER_LOG = "ignore:You are trying to `self.log\\(\\)`:UserWarning"


@pytest.mark.filterwarnings(NO_TRAINER_LOG)
@pytest.mark.parametrize("shape", ["emd", "chamfer"])
def test_the_whole_lightning_training_step_has_no_host_sync(shape, monkeypatch):
    # training_step itself (forward, loss, the non-finite check, the logging calls) and the
    # backward, as a GPU would run them (value checks off), for two steps.
    torch.manual_seed(0)
    config = GlissandoConfig.tiny()
    module = _lightning_module(config, LossConfig(shape=shape, emd_cpu_path="torch"))
    batch = _training_batch(config, b=3)
    with sync_free_except_emd(monkeypatch):
        for step in range(2):
            loss = module.training_step(batch, step)
            loss.backward()
    assert bool(torch.isfinite(loss))
    module.check_non_finite_losses()  # nothing recorded: no error


@pytest.mark.filterwarnings(NO_TRAINER_LOG)
def test_a_non_finite_loss_is_reported_after_a_sync_free_step(monkeypatch):
    # With the value checks off (an accelerator), a non-finite loss does not stop the step
    # (that would read the loss on the host); the first one is recorded on the device and
    # check_non_finite_losses (every log_every_n_steps steps) names it.
    torch.manual_seed(0)
    config = GlissandoConfig.tiny()
    module = _lightning_module(config, LossConfig(shape="chamfer"))
    batch = _training_batch(config, b=2)
    real = losses.glissando_loss
    calls = {"n": 0}

    def poisoned(output, batch, loss_config):
        terms = real(output, batch, loss_config)
        calls["n"] += 1
        if calls["n"] in (2, 3):  # batches 1 and 2: only the first is reported
            terms["pose"] = terms["pose"] * float("nan")
            terms["loss"] = terms["loss"] + terms["pose"]
        return terms

    monkeypatch.setattr(losses, "glissando_loss", poisoned)
    with sync_free_except_emd(monkeypatch):
        for batch_idx in range(4):
            module.training_step(batch, batch_idx)
    with pytest.raises(Exception, match=r"non-finite training loss at step 0 \(epoch 0, batch 1\)"):
        module.check_non_finite_losses()
    try:
        module.check_non_finite_losses()
    except Exception as err:
        assert "pose=nan" in str(err) and "last good checkpoint" in str(err)
        assert "GLISSANDO_VALUE_CHECKS=always" in str(err)
    # With the checks on (CPU, "auto"), the step itself stops at once.
    calls["n"] = 1
    with pytest.raises(Exception, match=r"non-finite training loss at step 0 \(epoch 0, batch 7\)"):
        module.training_step(batch, 7)


@pytest.mark.parametrize("rotation_repr", ["6d", "axis_twist"])
def test_pose_options_training_step_has_no_host_sync(rotation_repr, monkeypatch):
    # The symmetry rule of the axes loss is evaluated on the device (categories' tensor rule).
    torch.manual_seed(0)
    config = GlissandoConfig.tiny().replace(
        point_encoder=False, rotation_repr=rotation_repr, **POSE_OPTIONS
    )
    model = GlissandoNet(config).train()
    batch = _training_batch(config, b=4)
    loss = LossConfig(shape="chamfer", pose_form="decoupled", rotation_loss="axes")
    terms = _assert_step_has_no_host_sync(model, batch, loss, monkeypatch)
    assert float(terms["rotation"]) > 0
    assert model.pose_heads.rotation[-1].weight.grad.abs().sum() > 0
