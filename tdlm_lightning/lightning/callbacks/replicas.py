"""Replica spawning at the waiting time t_w (Appendix C)."""

from __future__ import annotations

from typing import Any

import lightning as L

from tdlm_lightning.io.run_dir import BEFORE_SPAWN_CHECKPOINT
from tdlm_lightning.lightning.callbacks.checkpointing import MdCheckpoint


class ReplicaSpawner(L.Callback):
    """At MD step `t_w_step` (`RunSteps.spawn`), copy each of the N_s samples into N_r replicas with
    fresh velocities.

    The replicas share the sample's positions and get new Maxwell-Boltzmann velocities at T
    from the optimizer's own generator; from then on all N_s * N_r replicas are integrated in
    the one batched machine, with the same optimizer (its param_groups hold the same
    Parameter objects) and the same MD step count. The spawned layout is part of the machine's
    checkpoint, so a resumed run continues with the replicas it had.

    With a `checkpoint` callback it first saves `checkpoints/before_t_w.ckpt`: a run with a later
    t_w (and the same seed and other settings) has the same trajectory up to here, so it can
    start from that file (`ckpt_path=...`) instead of recomputing it.
    """

    def __init__(self, n_replicas: int, t_w_step: int, checkpoint: MdCheckpoint | None = None) -> None:
        self.n_replicas = n_replicas
        self.t_w_step = t_w_step
        self.checkpoint = checkpoint

    def next_md_step(self, step: int) -> int | None:
        return self.t_w_step if step < self.t_w_step else None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._maybe_spawn(trainer, pl_module)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        self._maybe_spawn(trainer, pl_module)

    def _maybe_spawn(self, trainer: L.Trainer, machine: L.LightningModule) -> None:
        if machine.md_step == self.t_w_step and machine.n_replicas == 1:
            if self.checkpoint is not None:
                self.checkpoint.save(trainer, BEFORE_SPAWN_CHECKPOINT)
            machine.spawn_replicas(self.n_replicas)  # which draws the replicas' fresh velocities
