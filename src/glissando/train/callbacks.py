"""Callbacks, the CSV logger and checkpoint I/O of a training run.

- :class:`AtomicCheckpointIO`: checkpoints written to a temporary file, fsynced, then renamed, so
  a kill never leaves a truncated ``last.ckpt``;
- :class:`StepCheckpoint`: ``last.ckpt`` every N optimizer steps and at the end (never with
  non-finite weights);
- :class:`TextProgress`: one progress line every N steps, for logs and non-terminals;
- :class:`ExitAfterStep`: a test hook that kills the process after a step (``--resume`` tests);
- :class:`ResumableCSVLogger`: ``RUN/metrics.csv`` (``step,epoch,name,value``), continuous across
  resumes; :func:`read_metrics_csv` reads it back.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import Logger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_only

#: Environment variable read by a test hook: exit the process (``os._exit(17)``, as a kill would)
#: right after this optimizer step; used to test ``--resume``.
EXIT_AFTER_STEP_ENV = "GLISSANDO_EXIT_AFTER_STEP"
EXIT_AFTER_STEP_CODE = 17


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file beside the target, fsync, then ``os.replace``."""

    def save_checkpoint(self, checkpoint, path, storage_options=None):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        with open(tmp, "wb") as handle:
            torch.save(checkpoint, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)


class StepCheckpoint(pl.Callback):
    """Write ``last.ckpt`` every ``every_n_steps`` optimizer steps and when training ends.

    Refuses to overwrite the last good checkpoint with non-finite weights.
    """

    def __init__(self, dirpath: Path, every_n_steps: int):
        self.dirpath = Path(dirpath)
        self.every_n_steps = int(every_n_steps)
        self._saved_step = -1

    def _weights_finite(self, pl_module) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in pl_module.parameters())

    def _save(self, trainer, pl_module):
        if trainer.global_step == self._saved_step:
            return
        if not self._weights_finite(pl_module):
            print(
                f"glissando train: weights are not finite at step {trainer.global_step}; "
                f"keeping the previous {self.dirpath / 'last.ckpt'}",
                file=sys.stderr,
            )
            return
        trainer.save_checkpoint(self.dirpath / "last.ckpt", weights_only=False)
        self._saved_step = trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step > 0 and trainer.global_step % self.every_n_steps == 0:
            self._save(trainer, pl_module)

    def on_train_end(self, trainer, pl_module):
        self._save(trainer, pl_module)

    def on_load_checkpoint(self, trainer, pl_module, checkpoint):
        # After the module's own hook read its position in the epoch (glissando_resume) and
        # before the training data are set up from it (--resume).
        if not epoch_in_progress(checkpoint) and getattr(pl_module, "resume_position", None):
            pl_module.resume_position = {**pl_module.resume_position, "batches": 0}
            pl_module.epoch_batches = 0


def epoch_in_progress(checkpoint: dict) -> bool:
    """Whether Lightning resumes ``checkpoint`` inside an epoch (one was started and not yet
    processed) rather than at the start of the next one.

    A checkpoint written after the last epoch ended (``on_train_end``) holds the epoch counter
    already advanced but the finished epoch's batch count; read together they said that the
    next epoch's batches were all done, so that epoch ran no batch: a finished run resumed with a
    larger ``trainer.max_epochs`` trained one epoch fewer than asked and reported the run
    complete. At the start of an epoch no batch of it is done."""
    try:
        current = checkpoint["loops"]["fit_loop"]["epoch_progress"]["current"]
        return current["started"] != current["processed"]
    except (KeyError, TypeError):
        return True  # not Lightning's layout: leave the position as it is


def snapshot_path(dirpath: Path, step: int) -> Path:
    """The checkpoint that ``trainer.save_at_steps`` keeps of optimizer step ``step``."""
    return Path(dirpath) / f"step_{int(step):07d}.ckpt"


class StepSnapshots(pl.Callback):
    """Keep a checkpoint of each optimizer step in ``steps`` (:func:`snapshot_path`).

    A budget curve evaluates these: one run gives every point. Steps already written (before a
    resume) are left as they are.
    """

    def __init__(self, dirpath: Path, steps):
        self.dirpath = Path(dirpath)
        self.steps = frozenset(int(s) for s in steps)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if step in self.steps and not snapshot_path(self.dirpath, step).is_file():
            trainer.save_checkpoint(snapshot_path(self.dirpath, step), weights_only=False)


class ExitAfterStep(pl.Callback):
    """Test hook (env ``GLISSANDO_EXIT_AFTER_STEP``): ``os._exit`` after that step (a kill)."""

    def __init__(self, step: int):
        self.step = int(step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step >= self.step:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_AFTER_STEP_CODE)


class TextProgress(pl.Callback):
    """One line every ``every`` steps (for logs and non-terminals): epoch, step, loss, speed."""

    def __init__(self, every: int = 10):
        self.every = max(1, int(every))
        self._start = None
        self._start_step = 0

    def on_train_start(self, trainer, pl_module):
        self._start = time.perf_counter()
        self._start_step = trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if step % self.every and step != trainer.estimated_stepping_batches:
            return
        loss = trainer.callback_metrics.get("train/loss")
        elapsed = time.perf_counter() - self._start
        rate = (step - self._start_step) / max(elapsed, 1e-9)
        total = trainer.estimated_stepping_batches
        eta = (total - step) / rate if rate > 0 and math.isfinite(total) else float("nan")
        loss_text = f"{float(loss):.4f}" if loss is not None else "-"
        print(
            f"  epoch {trainer.current_epoch + 1}/{trainer.max_epochs} step {step}/{total} "
            f"loss {loss_text} {rate:.2f} steps/s, eta {format_seconds(eta)}",
            flush=True,
        )

    def on_validation_end(self, trainer, pl_module):
        if trainer.sanity_checking:
            return
        shown = {
            k.split("/", 1)[1]: float(v)
            for k, v in trainer.callback_metrics.items()
            if k.startswith("val/")
        }
        if shown:
            text = " ".join(f"{k}={v:.4g}" for k, v in sorted(shown.items()))
            print(f"  validation after epoch {trainer.current_epoch + 1}: {text}", flush=True)


def format_seconds(seconds: float) -> str:
    """``"42s"`` or ``"3m05s"``; ``"?"`` for an unknown (non-finite) duration."""
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class ResumableCSVLogger(Logger):
    """A Lightning logger writing ``step,epoch,name,value`` rows to ``path``, line-buffered.

    On resume from step ``resume_step`` rows logged after it (by the run that was killed) are
    dropped, so the file holds one continuous curve. Only rank 0 writes.
    """

    def __init__(self, path: str | Path, resume_step: int | None):
        super().__init__()
        self.path = Path(path)
        self._handle = None
        self._resume_step = resume_step

    @property
    def name(self):
        return "csv"

    @property
    def version(self):
        return 0

    @property
    def save_dir(self):
        return str(self.path.parent)

    @rank_zero_only
    def _open(self):
        if self._handle is not None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self._resume_step is not None and self.path.exists():
            with open(self.path, newline="") as handle:
                rows = [r for r in csv.DictReader(handle) if int(r["step"]) < self._resume_step]
            with open(self.path, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=["step", "epoch", "name", "value"])
                writer.writeheader()
                writer.writerows(rows)
        fresh = not self.path.exists() or self._resume_step is None
        self._handle = open(self.path, "w" if fresh else "a", newline="", buffering=1)
        self._writer = csv.writer(self._handle)
        if fresh:
            self._writer.writerow(["step", "epoch", "name", "value"])

    @rank_zero_only
    def log_hyperparams(self, params, *args, **kwargs):
        self._open()

    @rank_zero_only
    def log_metrics(self, metrics, step=None):
        self._open()
        epoch = metrics.get("epoch", "")
        for name, value in metrics.items():
            if name == "epoch":
                continue
            self._writer.writerow([step, int(epoch) if epoch != "" else "", name, f"{value:.8g}"])

    @rank_zero_only
    def finalize(self, status):
        if self._handle is not None:
            self._handle.close()
            self._handle = None


def read_metrics_csv(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``RUN/metrics.csv`` -> ``{name: [(step, value), ...]}`` in file order."""
    curves: dict[str, list[tuple[int, float]]] = {}
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            curves.setdefault(row["name"], []).append((int(row["step"]), float(row["value"])))
    return curves
