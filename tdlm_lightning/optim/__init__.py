"""Langevin molecular-dynamics integrators as torch optimizers."""

from tdlm_lightning.optim.langevin import LangevinOptimizer
from tdlm_lightning.optim.walls import reflect_, reflect_workspace

__all__ = ["LangevinOptimizer", "reflect_", "reflect_workspace"]
