"""Exact, atomic checkpoints every K MD steps and on SIGTERM / SIGUSR1 (SLURM pre-emption).

A checkpoint is Lightning's full dump (`Trainer.save_checkpoint`): the simulation's state
(positions, E(0), MD step, replica layout), the optimizer's state (velocities and its generator),
every reporter's state (the tidy table, the measurement clocks, the t_w snapshots, the overlap
matrices) and the loops. The
integration uses no other random numbers, so resuming from it continues the same trajectory
bit for bit. `AtomicCheckpointIO` writes it to a temporary file, fsyncs it and renames it over
`last.ckpt`, so a kill at any instant leaves the previous checkpoint readable; the one it replaces stays as
`previous.ckpt`, the way back should `last.ckpt` be damaged later (`io.checkpoint_file`). Each
checkpoint records its format (`io.checkpoint_file.FORMAT`), so another version's is named as
such. A run shared by several processes
(`trainer.devices`) has one checkpoint of the whole run, gathered from every rank and written
by rank 0 (`lightning.strategy`), which resumes with the same trainer.devices only; a signal to
any of its processes stops them all at the end of the integration chunk. The saving is a
reporter (listed last, so the files are never behind the checkpoint) and a callback (the
signal handlers and the checkpoint's own entries).
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.io.checkpoint_file import FORMAT, FORMAT_KEY
from tdlm_lightning.io.run_dir import LAST_CHECKPOINT, PREVIOUS_CHECKPOINT, RunDir
from tdlm_lightning.simulation import Simulation, SimulationView
from tdlm_lightning.simulation.sharding import DEVICES_KEY, check_devices

log = logging.getLogger(__name__)
SIGNALS = (signal.SIGTERM, signal.SIGUSR1)


class RunInterrupted(RuntimeError):
    """The run stopped early on a signal after saving its checkpoint; resume with ckpt_path=last."""


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, each file written atomically (`io.atomic`); `last.ckpt`
    keeps the file it replaces as `previous.ckpt`."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        path = Path(path)
        keep = path.with_name(PREVIOUS_CHECKPOINT) if path.name == LAST_CHECKPOINT else None
        atomic_write(path, lambda f: torch.save(checkpoint, f), keep=keep)


class MdCheckpoint(L.Callback):
    """Saves `last.ckpt` every `every_steps` MD steps (0: never in between), at the end, and when a
    signal arrives; as a reporter of `simulation`, at its stops after the one training began at."""

    def __init__(self, simulation: Simulation, run_dir: str | Path, every_steps: int = 0,
                 on_signal: bool = True) -> None:
        self.simulation = simulation
        self.path = RunDir(run_dir).last_checkpoint
        self.every_steps = every_steps
        self.on_signal = on_signal
        self.signal_received: int | None = None
        self._previous_handlers: dict[int, Any] = {}
        self.trainer: L.Trainer | None = None
        self._started_at: int | None = None  # the MD step training began at: saved already, or t = 0

    def next_step(self, step: int) -> int | None:
        return (step // self.every_steps + 1) * self.every_steps if self.every_steps else None

    def _handle(self, signum: int, frame: Any) -> None:
        self.signal_received = signum
        if self.simulation.shards.size == 1:  # shared runs stop together, at a chunk end
            self.simulation.interrupt()

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self.trainer = trainer

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.on_signal:
            for sig in SIGNALS:
                self._previous_handlers[sig] = signal.signal(sig, self._handle)

    def report(self, view: SimulationView) -> None:
        if self._started_at is None:
            self._started_at = view.step
            return
        trainer = self.trainer
        received = trainer.strategy.reduce(torch.tensor(self.signal_received or 0, device=view.images.device),
                                           reduce_op="max")
        if received:  # on any rank
            self.signal_received = int(received)
            self.save()
            log.warning("signal %d received: checkpoint saved at MD step %d; resume with ckpt_path=last",
                        self.signal_received, view.step)
            trainer.should_stop = True
        elif (self.every_steps and view.step % self.every_steps == 0) or view.step >= view.total_steps:
            self.save()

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

    def save(self, name: str = LAST_CHECKPOINT) -> None:
        """Write the full checkpoint to checkpoints/<name> (through the trainer's `AtomicCheckpointIO`);
        every rank takes part in making it (the whole run's state is gathered), rank 0 alone writes it."""
        self.trainer.save_checkpoint(self.path.with_name(name), weights_only=False)
