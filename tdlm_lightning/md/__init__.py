"""Langevin molecular-dynamics integrators as torch optimizers (the step itself: `md.functional`)."""

from tdlm_lightning.md.langevin import LangevinOptimizer
from tdlm_lightning.md.walls import reflect_, reflect_workspace

__all__ = ["LangevinOptimizer", "reflect_", "reflect_workspace"]
