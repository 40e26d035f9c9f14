"""``fit``: train a resolved config into a run folder (``glissando train``).

A run directory ``RUN`` holds::

    RUN/config.yaml               resolved config (resume reads it back)
    RUN/checkpoints/last.ckpt     every ``trainer.checkpoint_every_n_steps`` steps and at the end
    RUN/checkpoints/best.ckpt     best validation ``trainer.monitor`` so far
    RUN/checkpoints/step_NNNNNNN.ckpt  the steps of ``trainer.save_at_steps``
    RUN/metrics.csv               long-format log: step, epoch, name, value (survives resume)
    RUN/tensorboard/              TensorBoard event files
    RUN/summary.json              written when training finishes

Checkpoints are written atomically (temporary file + ``os.replace``), so a kill never leaves a
truncated ``last.ckpt``; ``resume=True`` continues from it with the same step count.
Checkpoint contents follow docs/internals.md: ``hyper_parameters`` is
``{"model": GlissandoConfig dict, "categories": [...], "train": resolved config}`` (plain types)
and model weights are the ``state_dict`` entries prefixed ``model.``; they load with
:func:`glissando.weights.load_training_checkpoint`.
"""

from __future__ import annotations

import copy
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import TensorBoardLogger

from glissando.errors import UserError
from glissando.train.callbacks import (
    EXIT_AFTER_STEP_ENV,
    AtomicCheckpointIO,
    ExitAfterStep,
    ResumableCSVLogger,
    StepCheckpoint,
    StepSnapshots,
    TextProgress,
)
from glissando.train.config import model_config_from, save_config, validate_config
from glissando.train.data import GlissandoDataModule, dataset_categories, fit_pose_prior
from glissando.train.module import GlissandoLightningModule


def _is_global_rank_zero() -> bool:
    # Set by Lightning's DDP launcher, torchrun and SLURM for every process but the first.
    for var in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK"):
        value = os.environ.get(var)
        if value not in (None, "", "0"):
            return False
    return True


def resumable_step(checkpoint: Path, model_config=None) -> int:
    """The global step of a ``last.ckpt`` to resume from, after checking that the file is a whole
    Glissando training checkpoint (a truncated, empty or foreign file is a `UserError` naming it,
    before any work, instead of an error deep inside Lightning) and, given the resolved
    ``model_config``, that it holds a network of that architecture (``--set model.*`` of another
    one would fail in Lightning's state-dict loading, or first allocate the new network)."""
    from glissando.weights import model_from_training_checkpoint, read_torch_checkpoint

    state = read_torch_checkpoint(checkpoint)
    step = state.get("global_step") if isinstance(state, dict) else None
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise UserError(
            f"--resume: {checkpoint} is not a Lightning training checkpoint (no global_step); "
            "delete it to start over, or resume from another run"
        )
    # The weights and model config are whole and consistent (the file is read once here).
    model, _ = model_from_training_checkpoint(state, checkpoint)
    if model_config is not None and model.config != model_config:
        saved, asked = model.config.to_dict(), model_config.to_dict()
        changed = [
            f"model.{k}: {saved[k]!r} -> {asked[k]!r}" for k in saved if saved[k] != asked[k]
        ]
        raise UserError(
            f"--resume: {checkpoint} holds a network of another architecture than the config "
            f"asks for ({'; '.join(changed)[:300]}); a resumed run keeps its architecture: "
            "leave the model settings as they were, or start a new run"
        )
    return step


def fit(
    config: dict,
    run_dir: str | Path,
    resume: bool = False,
    extra_callbacks: Sequence[Any] = (),
) -> dict:
    """Train ``config`` into ``run_dir``; returns a summary dict (also in ``RUN/summary.json``).

    ``resume=True`` continues from ``RUN/checkpoints/last.ckpt`` (error when there is none).
    """
    run_dir = Path(run_dir)
    checkpoint_dir = run_dir / "checkpoints"
    last = checkpoint_dir / "last.ckpt"
    ckpt_path = None
    resume_step = None
    if resume:
        if not last.is_file():
            raise UserError(f"--resume: no checkpoint {last} to resume from")
        ckpt_path = str(last)
        resume_step = resumable_step(last, model_config_from(config["model"]))
    validate_config(config, "config")
    if _is_global_rank_zero():
        save_config(config, run_dir / "config.yaml")

    pl.seed_everything(int(config["seed"]), workers=True, verbose=False)
    model_config = model_config_from(config["model"])
    data_module = GlissandoDataModule(config, model_config)
    data_module.setup("fit")
    categories = config["data"]["categories"] or dataset_categories(data_module.train_set)
    hparams = {
        "model": model_config.to_dict(),
        "categories": list(categories),
        "train": copy.deepcopy(config),
    }
    module = GlissandoLightningModule(**hparams)
    if model_config.pose_prior and ckpt_path is None:
        # A resumed run reads the means back from its checkpoint (model buffers).
        module.model.set_pose_prior(
            *fit_pose_prior(
                data_module.train_set, model_config.num_categories, model_config.image_size
            )
        )

    trainer_cfg = config["trainer"]
    callbacks: list[Any] = [
        StepCheckpoint(checkpoint_dir, trainer_cfg["checkpoint_every_n_steps"]),
        LearningRateMonitor(logging_interval="step"),
    ]
    if trainer_cfg["save_at_steps"]:
        callbacks.append(StepSnapshots(checkpoint_dir, trainer_cfg["save_at_steps"]))
    has_val = data_module.val_set is not None
    keeps_best = has_val and bool(trainer_cfg["monitor"])
    if keeps_best:
        callbacks.append(
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="best",
                monitor=trainer_cfg["monitor"],
                mode=trainer_cfg["monitor_mode"],
                save_top_k=1,
                save_last=False,
                auto_insert_metric_name=False,
                enable_version_counter=False,
            )
        )
    bar = trainer_cfg["progress_bar"]
    if bar == "auto":
        bar = "tqdm" if sys.stderr.isatty() else "text"
    if bar == "tqdm":
        callbacks.append(TQDMProgressBar(refresh_rate=1))
    elif bar == "text":
        callbacks.append(TextProgress(every=trainer_cfg["log_every_n_steps"]))
    exit_after = os.environ.get(EXIT_AFTER_STEP_ENV)
    if exit_after:
        callbacks.append(ExitAfterStep(int(exit_after)))
    callbacks.extend(extra_callbacks)

    loggers = [
        ResumableCSVLogger(run_dir / "metrics.csv", resume_step),
        TensorBoardLogger(save_dir=str(run_dir), name="tensorboard", version=""),
    ]
    trainer = pl.Trainer(
        default_root_dir=str(run_dir),
        accelerator=trainer_cfg["accelerator"],
        devices=trainer_cfg["devices"],
        num_nodes=trainer_cfg["num_nodes"],
        strategy=trainer_cfg["strategy"],
        precision=trainer_cfg["precision"],
        max_epochs=trainer_cfg["max_epochs"],
        max_steps=trainer_cfg["max_steps"],
        gradient_clip_val=trainer_cfg["gradient_clip_val"],
        sync_batchnorm=bool(trainer_cfg["sync_batchnorm"]),
        log_every_n_steps=trainer_cfg["log_every_n_steps"],
        check_val_every_n_epoch=trainer_cfg["val_every_n_epochs"],
        limit_val_batches=trainer_cfg["limit_val_batches"],
        num_sanity_val_steps=0,
        callbacks=callbacks,
        logger=loggers,
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=bar == "tqdm",
        # Without validation there is no best checkpoint to keep, and Lightning would add its own
        # epoch-end ModelCheckpoint (StepCheckpoint writes last.ckpt either way).
        enable_checkpointing=keeps_best,
        enable_model_summary=False,
        deterministic=trainer_cfg["deterministic"],
        use_distributed_sampler=False,  # the data module makes its own (see _loader)
    )
    start = time.perf_counter()
    trainer.fit(module, datamodule=data_module, ckpt_path=ckpt_path)
    best = None
    for callback in callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.best_model_path:
            best = {
                "path": callback.best_model_path,
                "monitor": callback.monitor,
                "score": float(callback.best_model_score),
            }
    summary = {
        "run_dir": str(run_dir),
        "global_step": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "seconds": time.perf_counter() - start,
        "resumed_from_step": resume_step,
        "last_checkpoint": str(last),
        "best_checkpoint": best,
        "skipped_samples": int(module.skipped_samples),
        "train_samples": len(data_module.train_set),
        "val_samples": len(data_module.val_set) if has_val else 0,
        "interrupted": bool(trainer.interrupted),
    }
    if trainer.is_global_zero:
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
