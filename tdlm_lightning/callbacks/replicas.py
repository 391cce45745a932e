"""Replica spawning at the waiting time t_w (Appendix C)."""

from __future__ import annotations

from typing import Any

import lightning as L

from tdlm_lightning.callbacks.checkpointing import BEFORE_SPAWN, MdCheckpoint
from tdlm_lightning.machine import md_steps


class ReplicaSpawner(L.Callback):
    """At MD step t_w, copy each of the N_s samples into N_r replicas with fresh velocities.

    The replicas share the sample's positions and get new Maxwell-Boltzmann velocities at T
    from the optimizer's own generator; from then on all N_s * N_r replicas are integrated in
    the one batched machine, with the same optimizer (its param_groups hold the same
    Parameter objects) and the same MD step count. The spawned layout is part of the machine's
    checkpoint, so a resumed run continues with the replicas it had.

    With a `checkpoint` callback it first saves `checkpoints/before_t_w.ckpt`: a run with a later
    t_w (and the same seed and other settings) has the same trajectory up to here, so it can
    start from that file (`ckpt_path=...`) instead of recomputing it.
    """

    def __init__(self, n_replicas: int, t_w: float, checkpoint: MdCheckpoint | None = None) -> None:
        if n_replicas < 2:
            raise ValueError(f"replicas.n_replicas must be >= 2 to spawn replicas, got {n_replicas}")
        self.n_replicas = n_replicas
        self.t_w = t_w
        self.checkpoint = checkpoint
        self.t_w_step: int | None = None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self.t_w_step = md_steps(self.t_w, pl_module.hparams.dt, "replicas.t_w")
        if self.t_w_step >= pl_module.total_steps:
            raise ValueError(f"replicas.t_w={self.t_w} must be < t_max={pl_module.hparams.t_max}")

    def next_md_step(self, step: int) -> int | None:
        return self.t_w_step if step < self.t_w_step else None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._maybe_spawn(trainer, pl_module)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        self._maybe_spawn(trainer, pl_module)

    def _maybe_spawn(self, trainer: L.Trainer, machine: L.LightningModule) -> None:
        if machine.md_step == self.t_w_step and machine.n_replicas == 1:
            if self.checkpoint is not None:
                self.checkpoint.save(trainer, BEFORE_SPAWN)
            machine.spawn_replicas(self.n_replicas)
            trainer.optimizers[0].resample_velocities()
