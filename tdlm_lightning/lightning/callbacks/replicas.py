"""Replica spawning at the waiting time t_w (Appendix C), and the quench it makes.

At the paper's friction the velocities relax on 1/friction, so at t_w the machine can be far
hotter than the bath. Fresh Maxwell-Boltzmann velocities at kT (`maxwell`, the paper's spawn)
then quench every replica from the machine's kinetic temperature to kT at once, and what follows
mixes the age t_w with the depth of that quench. The other spawn (`inherit`) hands every replica
its sample's velocities: the replicas of a sample then differ only by their thermostat noise, and
no quench happens at t_w. Either way the depth T_kin(t_w) / kT is recorded (quantity
`quench_depth`, t = 0 after t_w): layer 0 is that of all degrees of freedom, layers 1..L-1 that
of the hidden spins S_l alone, each the mean over the samples.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch

from tdlm_lightning.io.run_dir import BEFORE_SPAWN_CHECKPOINT
from tdlm_lightning.lightning.callbacks.checkpointing import MdCheckpoint
from tdlm_lightning.lightning.callbacks.recorder import RunRecorder
from tdlm_lightning.md.plan import pack_velocities
from tdlm_lightning.physics.state import REPLICA_DIM, TdlmState

VELOCITIES = ("maxwell", "inherit")
"""The replicas' velocities at t_w: fresh Maxwell-Boltzmann at kT, or their sample's."""


class ReplicaSpawner(L.Callback):
    """At MD step `t_w_step` (`RunSteps.spawn`), copy each of the N_s samples into N_r replicas.

    The replicas share the sample's positions; their velocities are fresh Maxwell-Boltzmann at kT
    from the optimizer's own generator (`velocities="maxwell"`) or the sample's own
    (`"inherit"`). From then on all N_s * N_r replicas are integrated in the one batched machine,
    with the same optimizer (its param_groups hold the same Parameter objects) and the same MD
    step count. The spawned layout is part of the machine's checkpoint, so a resumed run
    continues with the replicas it had. With a `recorder`, the quench depth T_kin(t_w) / kT is
    recorded just before the spawn (see the module).

    With a `checkpoint` callback it first saves `checkpoints/before_t_w.ckpt`: a run with a later
    t_w, or the other `velocities` (and the same seed and other settings), has the same
    trajectory up to here, so it can start from that file (`ckpt_path=...`) instead of
    recomputing it.
    """

    def __init__(self, n_replicas: int, t_w_step: int, checkpoint: MdCheckpoint | None = None,
                 recorder: RunRecorder | None = None, velocities: str = "maxwell") -> None:
        if velocities not in VELOCITIES:
            raise ValueError(f"velocities must be one of {VELOCITIES}, got {velocities!r}")
        self.n_replicas = n_replicas
        self.t_w_step = t_w_step
        self.checkpoint = checkpoint
        self.recorder = recorder
        self.velocities = velocities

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
            if self.recorder is not None:
                self._record_quench_depth(machine)
            if self.velocities == "maxwell":
                machine.spawn_replicas(self.n_replicas)  # which draws the replicas' fresh velocities
            else:
                inherit_velocities(machine, self.n_replicas)

    def _record_quench_depth(self, machine: L.LightningModule) -> None:
        """T_kin / kT per replica of all its degrees of freedom (layer 0) and of each hidden layer's spins."""
        bath = machine.bath_temperature()
        mass = machine.hparams.mass
        optimizer = machine.integrator
        squares, dof = 0.0, 0
        for name, dim in REPLICA_DIM.items():
            velocity = optimizer.state[getattr(machine, name)]["velocity"].double()
            squares = squares + velocity.square().movedim(dim, 0).flatten(1).sum(dim=1)
            dof += velocity[(slice(None),) * dim + (0,)].numel()
        spins = optimizer.state[machine.S]["velocity"].double().square().mean(dim=(2, 3)).T  # [R, L-1]
        kinetic = mass * torch.cat([(squares / dof).unsqueeze(1), spins], dim=1)
        ratio = kinetic / bath if bath > 0 else torch.full_like(kinetic, math.nan)
        layers = list(range(kinetic.shape[1]))
        tags = {l: f"quench_depth/{'all' if l == 0 else f'l{l:02d}'}" for l in layers}
        self.recorder.record_replicas(machine, "quench_depth", ratio, layers, tags, t_w=machine.time,
                                      t_w_step=machine.md_step)


def inherit_velocities(machine: L.LightningModule, n_replicas: int) -> None:
    """Spawn `n_replicas` replicas of every sample that keep the sample's velocities as well as its
    positions, so that they differ only by the noise each replica draws from then on."""
    optimizer = machine.integrator
    params = TdlmState(machine.S, machine.J_in, machine.J_mid, machine.J_out)
    parents = [optimizer.state[p]["velocity"].clone() for p in params]
    machine.spawn_replicas(n_replicas, resample_velocities=False)
    for p, velocity, dim in zip(params, parents, REPLICA_DIM.values()):
        optimizer.state[p]["velocity"] = velocity.repeat_interleave(n_replicas, dim=dim)
    for group in optimizer.param_groups:
        pack_velocities(group, optimizer.state)
