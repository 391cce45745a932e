"""Langevin molecular-dynamics integrators as torch optimizers (the step itself: `md.functional`)."""

from tdlm_lightning.md.bare_step import bare_step
from tdlm_lightning.md.langevin import LangevinOptimizer
from tdlm_lightning.md.schedule import Protocol, TemperatureSchedule
from tdlm_lightning.md.walls import reflect_, reflect_workspace

__all__ = ["LangevinOptimizer", "Protocol", "TemperatureSchedule", "bare_step", "reflect_", "reflect_workspace"]
