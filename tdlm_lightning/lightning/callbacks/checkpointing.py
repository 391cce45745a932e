"""Exact, atomic checkpoints every K MD steps and on SIGTERM / SIGUSR1 (SLURM pre-emption).

A checkpoint is Lightning's full dump: the machine's state (positions, E(0), MD step, replica
layout), the optimizer's state (velocities and its generator), every callback's state (the tidy
table, the measurement clocks, the t_w snapshots, the overlap matrices) and the loops. The
integration uses no other random numbers, so resuming from it continues the same trajectory
bit for bit. It is written to a temporary file, fsynced and renamed over `last.ckpt`, so a kill
at any instant leaves the previous checkpoint readable; the one it replaces stays as
`previous.ckpt`, the way back should `last.ckpt` be damaged later (`io.checkpoint_file`). Each
checkpoint records its format (`io.checkpoint_file.FORMAT`), so another version's is named as
such. A run shared by several processes
(`trainer.devices`) has one checkpoint of the whole run, gathered from every rank and written
by rank 0 (`lightning.strategy`), which resumes with the same trainer.devices only; a signal to
any of its processes stops them all at the end of the integration chunk.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import Any

import lightning as L
import torch

from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.io.checkpoint_file import FORMAT, FORMAT_KEY
from tdlm_lightning.io.run_dir import LAST_CHECKPOINT, PREVIOUS_CHECKPOINT, RunDir
from tdlm_lightning.lightning.sharding import DEVICES_KEY, check_devices, world

log = logging.getLogger(__name__)
SIGNALS = (signal.SIGTERM, signal.SIGUSR1)


class RunInterrupted(RuntimeError):
    """The run stopped early on a signal after saving its checkpoint; resume with ckpt_path=last."""


class MdCheckpoint(L.Callback):
    """Saves `last.ckpt` every `every_steps` MD steps (0: never in between), at the end, and when a
    signal arrives."""

    def __init__(self, run_dir: str | Path, every_steps: int = 0, on_signal: bool = True) -> None:
        self.path = RunDir(run_dir).last_checkpoint
        self.every_steps = every_steps
        self.on_signal = on_signal
        self.signal_received: int | None = None
        self._previous_handlers: dict[int, Any] = {}
        self._machine: L.LightningModule | None = None

    def next_md_step(self, step: int) -> int | None:
        return (step // self.every_steps + 1) * self.every_steps if self.every_steps else None

    def _handle(self, signum: int, frame: Any) -> None:
        self.signal_received = signum
        if self._machine is not None and world(self._machine)[1] == 1:  # shared runs stop together, at a chunk end
            self._machine.interrupt_requested = True

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._machine = pl_module
        if self.on_signal:
            for sig in SIGNALS:
                self._previous_handlers[sig] = signal.signal(sig, self._handle)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        step = pl_module.md_step
        received = trainer.strategy.reduce(torch.tensor(self.signal_received or 0, device=pl_module.device),
                                           reduce_op="max")
        if received:  # on any rank
            self.signal_received = int(received)
            self.save(trainer)
            log.warning("signal %d received: checkpoint saved at MD step %d; resume with ckpt_path=last",
                        self.signal_received, step)
            trainer.should_stop = True
        elif (self.every_steps and step % self.every_steps == 0) or step >= pl_module.total_steps:
            self.save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._restore_handlers()

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self._restore_handlers()

    def _restore_handlers(self) -> None:
        for sig, handler in self._previous_handlers.items():
            signal.signal(sig, handler)
        self._previous_handlers.clear()

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        checkpoint[DEVICES_KEY] = trainer.world_size
        checkpoint[FORMAT_KEY] = FORMAT

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        check_devices(checkpoint, trainer.world_size)

    def save(self, trainer: L.Trainer, name: str = LAST_CHECKPOINT) -> None:
        """Write the full checkpoint atomically to checkpoints/<name> (`last.ckpt` keeps the one it
        replaces as `previous.ckpt`); every rank takes part in making it (the whole run's state is
        gathered), rank 0 alone writes it."""
        checkpoint = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
        if not trainer.is_global_zero:
            return
        keep = self.path.with_name(PREVIOUS_CHECKPOINT) if name == LAST_CHECKPOINT else None
        atomic_write(self.path.with_name(name), lambda f: torch.save(checkpoint, f), keep=keep)
