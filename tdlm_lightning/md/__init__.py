"""Langevin molecular-dynamics integrators as torch optimizers (the step itself: `md.functional`)."""

from tdlm_lightning.md.langevin import LangevinOptimizer
from tdlm_lightning.md.schedule import Protocol, TemperatureSchedule
from tdlm_lightning.md.walls import reflect_, reflect_workspace

__all__ = ["LangevinOptimizer", "Protocol", "TemperatureSchedule", "reflect_", "reflect_workspace"]
