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
from collections.abc import Callable

import torch

from tdlm_lightning.physics.state import REPLICA_DIM
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.reporters.recorder import RunRecorder
from tdlm_lightning.simulation.simulation import Simulation


class ReplicaSpawner:
    """At MD step `t_w_step` (`RunSteps.spawn`), copy each of the N_s samples of `simulation` into
    N_r replicas (`Simulation.spawn_replicas`, `velocities` "maxwell" or "inherit").

    From then on all N_s * N_r replicas are integrated in the one batched simulation, with the
    same optimizer and MD step count; the spawned layout is part of its checkpoint, so a resumed
    run continues with the replicas it had. With a `recorder`, the quench depth T_kin(t_w) / kT
    is recorded just before the spawn (see the module). `before_spawn` is called first: a
    Lightning run saves `checkpoints/before_t_w.ckpt` there, from which a run with a later t_w or
    the other `velocities` (and the same seed and other settings) can start instead of
    recomputing the same trajectory up to here.
    """

    def __init__(self, simulation: Simulation, n_replicas: int, t_w_step: int, recorder: RunRecorder | None = None,
                 velocities: str = "maxwell", before_spawn: Callable[[], None] | None = None) -> None:
        self.simulation = simulation
        self.n_replicas = n_replicas
        self.t_w_step = t_w_step
        self.recorder = recorder
        self.velocities = velocities
        self.before_spawn = before_spawn

    def next_step(self, step: int) -> int | None:
        return self.t_w_step if step < self.t_w_step else None

    def report(self, view: SimulationView) -> None:
        if view.step == self.t_w_step and view.n_replicas == 1:
            if self.before_spawn is not None:
                self.before_spawn()
            if self.recorder is not None:
                self._record_quench_depth(view)
            self.simulation.spawn_replicas(self.n_replicas, self.velocities)

    def _record_quench_depth(self, view: SimulationView) -> None:
        """T_kin / kT per replica of all its degrees of freedom (layer 0) and of each hidden layer's spins."""
        bath = view.bath_temperature()
        mass = view.settings["mass"]
        velocities = view.velocities()
        squares, dof = 0.0, 0
        for velocity, dim in zip(velocities, REPLICA_DIM.values()):
            velocity = velocity.double()
            squares = squares + velocity.square().movedim(dim, 0).flatten(1).sum(dim=1)
            dof += velocity[(slice(None),) * dim + (0,)].numel()
        spins = velocities.S.double().square().mean(dim=(2, 3)).T  # [R, L-1]
        kinetic = mass * torch.cat([(squares / dof).unsqueeze(1), spins], dim=1)
        ratio = kinetic / bath if bath > 0 else torch.full_like(kinetic, math.nan)
        layers = list(range(kinetic.shape[1]))
        tags = {l: f"quench_depth/{'all' if l == 0 else f'l{l:02d}'}" for l in layers}
        self.recorder.record_replicas(view, "quench_depth", ratio, layers, tags, t_w=view.time, t_w_step=view.step)
