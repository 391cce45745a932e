"""The triton backend's MD step, with the spins' Langevin update fused into the forces' last pass.

`TritonForces.step_spins` moves the spins and their velocities in place while it forms their
forces, so the optimizer's step then moves the weights only (the spins' gradient is handed over
as None, which freezes them for it). That needs the fused optimizer on the philox stream, whose
device state the pass reads, at kT > 0 and with the TDLM's walls; anything else takes the
ordinary step: all the forces, then the optimizer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torch import Tensor

from tdlm_lightning.md import LangevinOptimizer
from tdlm_lightning.md.fused import step_coefficients
from tdlm_lightning.md.hyper import parse
from tdlm_lightning.physics.fused_forces import SpinStep, TritonForces
from tdlm_lightning.physics.hamiltonian import Forces
from tdlm_lightning.physics.state import TdlmState

__all__ = ["fusable_spin_step", "handed_over", "step_gradients"]


def fusable_spin_step(forces: Forces, optimizer: Any, spins: Tensor,
                      walls: tuple[float, float]) -> SpinStep | None:
    """The spins' step for `TritonForces.step_spins` where ``optimizer`` (or Lightning's wrapper of
    it) allows fusing it, else None."""
    raw = getattr(optimizer, "optimizer", optimizer)
    if not (isinstance(forces, TritonForces) and isinstance(raw, LangevinOptimizer) and raw.fused
            and raw.philox_state is not None and len(raw.param_groups) == 1):
        return None
    hyper = parse(raw.param_groups[0])
    if hyper.noise_std == 0 or hyper.bounds != walls:
        return None
    return SpinStep(step_coefficients(hyper.kick, hyper.drift, hyper.damping, hyper.noise_std, hyper.bounds,
                                      spins.dtype, spins.device), hyper.scheme == "paper", raw.philox_state)


def step_gradients(forces: Forces, optimizer: Any, state: TdlmState, walls: tuple[float, float],
                   compute: Callable[[], tuple[Tensor, TdlmState]]) -> TdlmState:
    """The gradients to hand to the optimizer for one MD step: ``compute()``'s, or where the spins'
    step fuses into the force pass, the weights' after that pass has moved the spins (S: None).
    ``state`` holds the optimizer's parameters."""
    spin_step = fusable_spin_step(forces, optimizer, state.S, walls)
    if spin_step is None:
        return compute()[1]
    velocity = getattr(optimizer, "optimizer", optimizer).state[state.S]["velocity"]
    return forces.step_spins(state, velocity, spin_step)._replace(S=None)


def handed_over(forces: Forces, optimizer: Any, spins: Tensor, walls: tuple[float, float]) -> TdlmState:
    """The force buffers as `step_gradients` hands them over (S: None where fused), so that a CUDA
    graph's layout key, taken before the first step, is the steps' own."""
    fused = fusable_spin_step(forces, optimizer, spins, walls) is not None
    return forces.grads._replace(S=None) if fused else forces.grads
