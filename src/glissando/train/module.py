"""The LightningModule of Glissando-Net: the loss (paper eq. 6, :mod:`glissando.losses`),
per-term logging, validation metrics, the optimiser and the lr schedule, and the resume state.

Hyper-parameters (plain types, saved in checkpoints; docs/internals.md): ``model``
(``GlissandoConfig.to_dict()``), ``categories`` (list of names) and ``train`` (the resolved
training config). Validation scores rotations with :func:`glissando.metrics.rotation_error_deg`
and :func:`glissando.categories.rotation_symmetric`, as evaluation does.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping

import lightning.pytorch as pl
import torch

from glissando import losses, metrics, ops
from glissando.categories import rotation_symmetric
from glissando.losses import LossConfig
from glissando.model import GlissandoConfig, GlissandoNet, predicted_category_ids


def category_input_of(model, batch: Mapping):
    """The batch's ``category_id`` when the model takes the category as input
    (`GlissandoConfig.category_input`), else None."""
    return batch.get("category_id") if model.config.category_input else None


def training_forward(model, batch: Mapping):
    """The network's training-mode call on a collated batch: the image and ``K_crop`` plus the
    ground-truth cloud, pose, (optional) precomputed point hierarchy and (for models that take
    it) the category."""
    return model(
        batch["image"],
        batch["K_crop"],
        points=batch.get("points"),
        rotation=batch["R"],
        translation=batch["t"],
        scale=batch["s"],
        hierarchy=batch.get("hierarchy"),
        category_id=category_input_of(model, batch),
    )


def validation_rotation_errors(R_pred: torch.Tensor, batch: Mapping) -> torch.Tensor:
    """``(B,)`` degrees, float32 on ``R_pred``'s device: the evaluation's rotation error
    (:func:`glissando.metrics.rotation_error_deg`) under its symmetry rule."""
    symmetric = rotation_symmetric(batch["symmetric"], batch["category"], batch["handle_visible"])
    errors = metrics.rotation_error_deg(
        R_pred.detach().double().cpu().numpy(), batch["R"].double().cpu().numpy(), symmetric
    )
    return torch.as_tensor(errors, dtype=torch.float32, device=R_pred.device).reshape(-1)


def channels_last_for(image: torch.Tensor, setting) -> bool:
    """Whether ``trainer.channels_last`` (``"auto"``, True or False) puts the image batch
    ``image (B, 3, H, W)`` in channels-last layout: ``"auto"`` does for CPU tensors, where
    oneDNN's convolutions take NHWC without reordering (docs/training.md, "CPU step profile");
    on GPUs the layout is left to the user."""
    if setting == "auto":
        return image.device.type == "cpu" and image.dim() == 4
    return bool(setting) and image.dim() == 4


def _torch_at_least(major: int, minor: int) -> bool:
    return tuple(int(v) for v in torch.__version__.split(".")[:2]) >= (major, minor)


#: Device types of torch's fused Adam / AdamW kernels (CPU since torch 2.4; CUDA since 2.0).
FUSED_OPTIMIZER_DEVICES = ("cpu", "cuda") if _torch_at_least(2, 4) else ("cuda",)


def total_grad_norm(grads: list[torch.Tensor]) -> torch.Tensor:
    """The 2-norm of all of ``grads`` together: one ``torch._foreach_norm`` call (torch >= 2.6's
    ``get_total_norm``), else a norm per tensor (older torch)."""
    if hasattr(torch.nn.utils, "get_total_norm"):
        return torch.nn.utils.get_total_norm(grads, 2.0)
    return torch.linalg.vector_norm(torch.stack([g.norm(2) for g in grads]), 2)


def make_optimizer(params, optim: Mapping) -> torch.optim.Optimizer:
    """The optimizer of a config's ``optim`` section over ``params``.

    ``optim.fused``: True asks torch's fused Adam / AdamW kernel (one call over every parameter
    instead of ~6 small ops per tensor; the same update to float rounding) and is an error for
    parameters it cannot take; ``"auto"`` uses it where every parameter is a floating-point
    tensor on a device of `FUSED_OPTIMIZER_DEVICES`, else the per-tensor loop; False always
    loops. SGD ignores it.
    """
    from glissando.errors import UserError

    params = list(params)
    kind = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW, "sgd": torch.optim.SGD}[
        optim["optimizer"]
    ]
    options = {"lr": float(optim["lr"]), "weight_decay": float(optim["weight_decay"])}
    fused = optim.get("fused", "auto")
    if kind is torch.optim.SGD or fused is False:
        return kind(params, **options)
    # torch checks the devices only at the first step, minutes into a run: checked here.
    unfit = [
        f"{p.dtype} on {p.device.type}"
        for p in params
        if not p.is_floating_point() or p.device.type not in FUSED_OPTIMIZER_DEVICES
    ]
    if unfit:
        if fused is True:
            raise UserError(
                f"optim.fused=true: torch's fused {optim['optimizer']} takes floating-point "
                f"tensors on {', '.join(FUSED_OPTIMIZER_DEVICES)}, got {unfit[0]} (set "
                "optim.fused to auto or false)"
            )
        return kind(params, **options)
    return kind(params, fused=True, **options)


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or infinite; the message names the step and every term."""


class GlissandoLightningModule(pl.LightningModule):
    """Glissando-Net with its loss (paper eq. 6), per-term logging and validation metrics.

    Hyper-parameters (plain types, saved in checkpoints): ``model`` (GlissandoConfig dict),
    ``categories`` (list of names) and ``train`` (the resolved training config).
    """

    def __init__(self, model: dict, categories: list, train: dict):
        super().__init__()
        self.save_hyperparameters()
        self.model = GlissandoNet(GlissandoConfig.from_dict(model))
        self.loss_config = LossConfig(**train["loss"])
        self.skipped_samples = 0
        # Position in the epoch, saved in checkpoints so a resumed run continues with the
        # batch the killed run would have seen next (EpochSampler.skip).
        self.epoch_batches = 0
        self.resume_position = None
        self._rng_to_restore = None
        # The deferred non-finite loss check (accelerators): see _note_non_finite.
        self._non_finite_where: torch.Tensor | None = None
        self._non_finite_values: torch.Tensor | None = None
        self._non_finite_names: list[str] = []
        # (detached predicted rotations, their targets) of a logging step, scored after it.
        self._rotation_to_score: tuple | None = None

    # -- steps ----------------------------------------------------------------------------
    def forward(self, batch: Mapping, training: bool):
        image = batch["image"]
        setting = self.hparams["train"].get("trainer", {}).get("channels_last", False)
        if channels_last_for(image, setting):
            # Same values; the convolutions (most of a CPU step) skip their layout reorders.
            batch = {**batch, "image": image.contiguous(memory_format=torch.channels_last)}
        if training:
            return training_forward(self.model, batch)
        return self.model(
            batch["image"], batch["K_crop"], category_id=category_input_of(self.model, batch)
        )

    def _world_size(self) -> int:
        trainer = self._trainer  # None outside a Trainer (direct calls in tests)
        return 1 if trainer is None else int(trainer.world_size)

    def _count_skipped(self, batch) -> None:
        skipped = batch.get("skipped") or []
        if skipped:
            if self.skipped_samples == 0:
                print(
                    f"glissando train: skipping a bad sample ({skipped[0]}); further bad "
                    "samples are counted in train/skipped_samples",
                    file=sys.stderr,
                )
            self.skipped_samples += len(skipped)

    def on_train_epoch_start(self):
        self.epoch_batches = 0

    def on_save_checkpoint(self, checkpoint):
        # Plain data (weights_only loading): the position in the epoch, the bad-sample count
        # and the global RNG state (the VAE's reparameterisation noise), so that a resumed
        # run repeats the uninterrupted run's steps exactly.
        checkpoint["glissando_resume"] = {
            "epoch": int(self.current_epoch),
            "batches": int(self.epoch_batches),
            "skipped_samples": int(self.skipped_samples),
            "torch_rng": torch.get_rng_state(),
        }

    def on_load_checkpoint(self, checkpoint):
        state = checkpoint.get("glissando_resume")
        if state is None:
            return
        self.resume_position = {"epoch": state["epoch"], "batches": state["batches"]}
        self.epoch_batches = int(state["batches"])
        self.skipped_samples = int(state["skipped_samples"])
        self._rng_to_restore = state["torch_rng"]

    def on_train_start(self):
        if self._rng_to_restore is not None:
            torch.set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None

    def training_step(self, batch, batch_idx):
        self.epoch_batches += 1
        if batch is None:  # every sample of the batch was bad
            return None
        self._count_skipped(batch)
        output = self(batch, training=True)
        terms = losses.glissando_loss(output, batch, self.loss_config)
        loss = terms["loss"]
        if ops.value_checks_enabled(loss):
            # Free for CPU tensors (and asked for with GLISSANDO_VALUE_CHECKS=always).
            if not torch.isfinite(loss):
                values = {k: float(v.detach()) for k, v in terms.items()}
                where = (self.global_step, self.current_epoch, batch_idx)
                raise NonFiniteLossError(self._non_finite_message(where, values))
        else:
            self._note_non_finite(terms, batch_idx)
        batch_size = int(batch["image"].shape[0])
        self.log_dict(
            {f"train/{k}": v.detach() for k, v in terms.items()},
            on_step=True,
            on_epoch=False,
            batch_size=batch_size,
            prog_bar=False,
            sync_dist=self._world_size() > 1,  # log the global batch's loss under DDP
        )
        self.log("train/skipped_samples", float(self.skipped_samples), batch_size=batch_size)
        if self.global_step % self._log_every() == 0:
            # The training crops' rotation error (the learning curve on training data beside
            # val/rot_err_deg) is scored in on_train_batch_end, which reads the host anyway on
            # these steps: training_step itself stays free of host synchronisations.
            keys = ("R", "symmetric", "category", "handle_visible")
            self._rotation_to_score = (output.rotation.detach(), {k: batch[k] for k in keys})
        return loss

    # -- non-finite losses ---------------------------------------------------------------
    # On an accelerator reading the loss every step would be a host synchronisation: the first
    # non-finite step (its step, epoch, batch and loss terms) is recorded on the device with
    # branch-free ops and read every trainer.log_every_n_steps steps (when logging reads the
    # values anyway) and at the end of each epoch. Its weights are then not finite, and
    # StepCheckpoint refuses to write them over the last good checkpoint.

    def _note_non_finite(self, terms: Mapping[str, torch.Tensor], batch_idx: int) -> None:
        loss = terms["loss"].detach()
        values = torch.stack([v.detach().float().reshape(()) for v in terms.values()])
        if self._non_finite_where is None:
            self._non_finite_names = list(terms)
            self._non_finite_where = loss.new_full((3,), -1, dtype=torch.int64)
            self._non_finite_values = torch.zeros_like(values)
        first = ~torch.isfinite(loss) & (self._non_finite_where[0] < 0)
        where = loss.new_tensor(
            [self.global_step, self.current_epoch, batch_idx], dtype=torch.int64
        )
        self._non_finite_where = torch.where(first, where, self._non_finite_where)
        self._non_finite_values = torch.where(first, values, self._non_finite_values)

    def check_non_finite_losses(self) -> None:
        """Raise `NonFiniteLossError` if a step recorded by the deferred check (accelerators)
        had a non-finite loss (a host synchronisation: call it every few steps)."""
        if self._non_finite_where is None:
            return
        where = [int(v) for v in self._non_finite_where.cpu()]
        if where[0] < 0:
            return
        values = dict(zip(self._non_finite_names, self._non_finite_values.cpu().tolist()))
        raise NonFiniteLossError(
            self._non_finite_message(where, values)
            + f" (found at step {self.global_step}: on an accelerator the loss is read every "
            "trainer.log_every_n_steps steps; GLISSANDO_VALUE_CHECKS=always reads it every step)"
        )

    def _non_finite_message(self, where, values: Mapping[str, float]) -> str:
        step, epoch, batch_idx = where
        terms = ", ".join(f"{k}={v:.6g}" for k, v in values.items())
        return (
            f"non-finite training loss at step {step} (epoch {epoch}, batch {batch_idx}): "
            f"{terms}. Training stopped; the last good checkpoint is kept (lower optim.lr, "
            "set trainer.gradient_clip_val, or check the data)."
        )

    def _log_every(self) -> int:
        trainer = self._trainer
        return 1 if trainer is None else max(1, int(trainer.log_every_n_steps))

    def on_train_batch_end(self, outputs, batch, batch_idx):
        if self._rotation_to_score is not None:
            rotation, targets = self._rotation_to_score
            self._rotation_to_score = None
            rot = validation_rotation_errors(rotation.float(), targets)
            self.log("train/rot_err_deg", rot.mean(), batch_size=int(rot.numel()))
            self.log("train/rot_err_median_deg", rot.median(), batch_size=int(rot.numel()))
        if self.global_step % self._log_every() == 0:
            self.check_non_finite_losses()

    def on_train_epoch_end(self):
        self.check_non_finite_losses()

    def on_before_optimizer_step(self, optimizer):
        grads = [p.grad.detach() for p in self.parameters() if p.grad is not None]
        if grads:
            # One foreach call, not a Python-level norm per parameter tensor (~160 per step).
            total = total_grad_norm(grads)
            self.log("train/grad_norm", total, on_step=True, on_epoch=False)

    def validation_step(self, batch, batch_idx):
        if batch is None:
            return None
        output = self(batch, training=False)
        batch_size = int(batch["image"].shape[0])
        metrics = {}
        if batch.get("points") is not None:
            chamfer = ops.chamfer_distance(output.points.float(), batch["points"].float())
            metrics["val/chamfer_x1000"] = 1000.0 * chamfer.mean()
            if self.loss_config.shape != "none":
                terms = losses.glissando_loss(output, batch, self.loss_config)
                metrics["val/loss_pose"] = terms["pose"]
                metrics["val/loss_scale"] = terms["scale"]
                if self.loss_config.w_nocs > 0:
                    metrics["val/loss_nocs"] = terms["nocs"]
        rot = validation_rotation_errors(output.rotation.float(), batch)
        trans = 100.0 * (output.translation.float() - batch["t"].float()).norm(dim=-1)
        metrics["val/rot_err_deg"] = rot.mean()
        metrics["val/rot_under_10deg"] = (rot < 10).float().mean()
        metrics["val/trans_err_cm"] = trans.mean()
        metrics["val/acc_10deg10cm"] = ((rot < 10) & (trans < 10)).float().mean()
        scale_ratio = output.scale.float() / batch["s"].float().reshape(-1)
        metrics["val/scale_err_pct"] = 100.0 * (scale_ratio - 1).abs().mean()
        if output.category_logits is not None and "category_id" in batch:
            predicted_id = predicted_category_ids(output.category_logits)
            metrics["val/category_acc"] = (
                (predicted_id == batch["category_id"].reshape(-1)).float().mean()
            )
        self.log_dict(metrics, on_step=False, on_epoch=True, batch_size=batch_size, sync_dist=True)

    # -- optimisation ------------------------------------------------------------------
    def configure_optimizers(self):
        optim = self.hparams["train"]["optim"]
        optimizer = make_optimizer(self.parameters(), optim)
        steps_per_epoch = steps_per_epoch_of(self.trainer)
        factor = LrFactor(
            list(optim["milestones"] or []),
            list(optim["gammas"] or []),
            int(optim.get("warmup_steps") or 0),
            steps_per_epoch,
        )
        # One step-interval scheduler for both the warm-up and the epoch milestones (chained
        # LambdaLRs would overwrite each other's lr).
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return [optimizer], [{"scheduler": scheduler, "interval": "step", "name": "lr"}]


def steps_per_epoch_of(trainer) -> int:
    """Optimizer steps per epoch (for epoch milestones on a step-interval scheduler)."""
    try:
        total = trainer.estimated_stepping_batches
        epochs = trainer.max_epochs
    except Exception:  # noqa: BLE001 - no trainer attached (unit tests): no milestones in steps
        return 1
    if epochs and epochs > 0 and math.isfinite(total):
        return max(1, int(total) // int(epochs))
    return max(1, int(getattr(trainer, "num_training_batches", 1) or 1))


class LrFactor:
    """lr factor at optimizer step ``step``: linear warm-up (0.01 -> 1 over ``warmup_steps``) times
    the product of ``gammas[i]`` for every ``milestones[i] <= epoch``, ``epoch = step //
    steps_per_epoch``.

    An object rather than a lambda so that the scheduler's state stays plain data (LambdaLR saves
    callable objects' ``__dict__``) and checkpoints load with ``weights_only=True``.
    """

    def __init__(self, milestones, gammas, warmup_steps: int = 0, steps_per_epoch: int = 1):
        self.milestones = [int(m) for m in milestones]
        self.gammas = [float(g) for g in gammas]
        self.warmup_steps = int(warmup_steps)
        self.steps_per_epoch = max(1, int(steps_per_epoch))

    def epoch_factor(self, epoch: int) -> float:
        factor = 1.0
        for milestone, gamma in zip(self.milestones, self.gammas):
            if epoch >= milestone:
                factor *= gamma
        return factor

    def __call__(self, step: int) -> float:
        warm = 1.0
        if self.warmup_steps > 0:
            warm = min(1.0, 0.01 + 0.99 * step / self.warmup_steps)
        return warm * self.epoch_factor(step // self.steps_per_epoch)
