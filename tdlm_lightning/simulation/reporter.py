"""What observes a simulation: the `Reporter` protocol and the read-only view it is shown.

A reporter says where the simulation must stop for it (`next_step`) and is shown the state at
every stop (`report`), so it measures on its own clock with no MD step skipped and no Python
work on the steps between. Reporters are shown the state in the order they are listed; one that
depends on another's result comes after it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from torch import Tensor

from tdlm_lightning.md.schedule import Protocol as TemperatureProtocol
from tdlm_lightning.physics.state import TdlmState
from tdlm_lightning.simulation.sharding import Shards

__all__ = ["Reporter", "SimulationView"]


@runtime_checkable
class Reporter(Protocol):
    """An observer of a simulation."""

    def next_step(self, step: int) -> int | None:
        """The first MD step after ``step`` that it must be shown (None: none)."""

    def report(self, view: SimulationView) -> None:
        """Called at every step the simulation stops at; acts only where it has something to do."""


class SimulationView:
    """A read-only view of a `Simulation`: its clock, state, energies, temperatures and layout."""

    def __init__(self, simulation: Any) -> None:
        """``simulation`` is the `simulation.Simulation` it shows (which makes its own view)."""
        self._simulation = simulation

    # ------------------------------------------------------------------ clock and layout
    @property
    def step(self) -> int:
        """The MD step reached."""
        return self._simulation.md_step

    @property
    def time(self) -> float:
        return self._simulation.time

    @property
    def total_steps(self) -> int:
        """The MD step of t_max."""
        return self._simulation.total_steps

    @property
    def settings(self) -> Mapping[str, Any]:
        """The simulation's constructor arguments (width, depth, dt, mass, ...)."""
        return self._simulation.settings

    @property
    def n_samples(self) -> int:
        return self._simulation.n_samples

    @property
    def n_replicas(self) -> int:
        """Replicas per sample: 1 before the spawn."""
        return self._simulation.n_replicas

    @property
    def n_total(self) -> int:
        """Replicas this process integrates."""
        return self._simulation.n_total

    @property
    def shards(self) -> Shards:
        """This process's block of the replicas (`simulation.sharding`)."""
        return self._simulation.shards

    @property
    def protocol(self) -> TemperatureProtocol:
        """The heat bath's kT(t)."""
        return self._simulation.protocol

    # ------------------------------------------------------------------------- the state
    @property
    def state(self) -> TdlmState:
        """S, J_in, J_mid, J_out (detached: to read, not to change)."""
        return TdlmState(*(t.detach() for t in self._simulation.state))

    def velocities(self) -> TdlmState:
        return TdlmState(*(v.detach() for v in self._simulation.velocities()))

    @property
    def images(self) -> Tensor:
        return self._simulation.tensors.images

    @property
    def test_images(self) -> Tensor:
        return self._simulation.tensors.test_images

    @property
    def boundaries(self) -> Any:
        """The data the boundaries were taken from (a teacher scenario's carries its teacher)."""
        return self._simulation.boundaries

    # ------------------------------------------------------------------- measured values
    def energies(self) -> Tensor:
        """Per-replica layer energies [R, L] at this step."""
        return self._simulation.energies()

    @property
    def initial_energy(self) -> Tensor:
        """E_l(0) per replica and layer [R, L]."""
        return self._simulation.tensors.initial_energy

    def energy_ratio(self) -> Tensor:
        return self._simulation.energy_ratio()

    def accuracies(self, split: str = "test") -> dict[str, Tensor]:
        """Per-replica accuracy [R] of the sign and tanh test networks on "test" or "train"."""
        return self._simulation.accuracies(split)

    def kinetic_temperature(self) -> Tensor:
        """Kinetic kT of every process's replicas (a 0-dim tensor; a collective)."""
        return self._simulation.kinetic_temperature()

    def bath_temperature(self) -> float:
        """The bath's kT of the next MD step."""
        return self._simulation.bath_temperature()
