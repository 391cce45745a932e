"""A TDLM run without Lightning: the `Simulation` (state, forces, integrator, temperature schedule,
MD clock, replicas, checkpoints) and the `Reporter`s that observe it through a read-only view."""

from tdlm_lightning.simulation.reporter import Reporter, SimulationView
from tdlm_lightning.simulation.simulation import WALLS, Simulation

__all__ = ["Reporter", "Simulation", "SimulationView", "WALLS"]
