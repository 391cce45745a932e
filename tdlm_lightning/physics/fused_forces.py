"""TritonForces: the closed-form forces with the hidden layers' passes fused (`kernels.triton_forces`).

Per call: the first layer's fields as a GEMM with the images (`physics.first_layer`: three
exact bf16 pieces on tensor cores in float32 where the images allow it), pass 1 (every
layer's squared residual norm per block of images), E_l = sqrt of their sum, pass 2 (dE/dS of
every hidden layer, d_1 and the blocks' shares of dE/dJ of the upper layers), and the first
layer's weight gradient as a GEMM with the images. Each pass reads the spins once, where the
torch path (`TorchForces`) makes about twenty passes.

`step_spins` is the MD step's form of the same call: pass 2 takes the spins' Langevin step in
place instead of writing dE/dS, so a step reads the spins twice and their velocities once and
writes both once; the weights' gradients come out as usual for the optimizer's step. The same
interface as `TorchForces` otherwise, on a CUDA device (or on CPU under TRITON_INTERPRET=1), for
the widths and dtypes whose tiles compile without register spills (`fits`; else `TorchForces`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from tdlm_lightning.kernels import triton_support
from tdlm_lightning.physics.first_layer import SplitFirstLayer, first_layer
from tdlm_lightning.physics.hamiltonian import empty_grads
from tdlm_lightning.physics.state import TdlmState

__all__ = ["SpinStep", "TritonForces"]


@dataclass(frozen=True)
class SpinStep:
    """What the fused pass needs of the spins' Langevin step: the step kernel's ``coefficients``
    (`md.fused.step_coefficients`, walls included), the scheme, and the philox stream's device
    state ``stream`` (`LangevinOptimizer.philox_state`), whose noise it makes."""

    coefficients: Tensor
    paper: bool
    stream: Tensor


class TritonForces:
    """dH/dx and the energies [R, L] from two fused Triton passes around the first layer's GEMMs."""

    @staticmethod
    def fits(state: TdlmState) -> bool:
        """Whether the widths and dtype have register tiles in the kernels (else `TorchForces` serves)."""
        kernels = triton_support.kernels_forces()
        return kernels.tile(max(state.S.shape[2], state.J_out.shape[1]), state.S.dtype) is not None

    @property
    def first_layer_path(self) -> str:
        """How the first layer's products run (recorded in run.json and checkpoints)."""
        return "bf16 split GEMMs" if isinstance(self.first, SplitFirstLayer) else "GEMMs"

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor, grads: TdlmState | None = None) -> None:
        kernels = triton_support.kernels_forces()
        n_hidden, R, N, M = state.S.shape
        n_out = labels.shape[1]
        if not self.fits(state):
            raise ValueError(f"TritonForces: width {max(N, n_out)} in {state.S.dtype} is beyond its register tiles "
                             f"({kernels.MAX_WIDTH}); use TorchForces")
        S = state.S
        side = kernels.padded_width(max(N, n_out))
        blocks = -(-M // kernels.tile(max(N, n_out), S.dtype)[0])
        self.grads = empty_grads(state) if grads is None else grads
        self.first = first_layer(images, R * N)  # on bf16 tensor cores where that is exact
        self.labels_t = labels.T.contiguous()
        self.fields = S.new_empty(R * N, M)
        self.d_first = S.new_empty(R * N, M)
        self.partial = S.new_empty(R, n_hidden + 1, blocks)
        self.partial_J = S.new_empty(R, blocks, n_hidden, side, side)

    def _energies(self, state: TdlmState) -> Tensor:
        """The first layer's fields and pass 1: E [R, L]."""
        S, J_in, J_mid, J_out = state
        self.first.fields(J_in.reshape(-1, J_in.shape[2]), out=self.fields)
        torch.ops.tdlm_triton.layer_norms_(self.fields, S, J_mid, J_out, self.labels_t, self.partial)
        return self.partial.sum(dim=2).sqrt_()

    def _weight_gradients(self, state: TdlmState) -> None:
        """dE/dJ from pass 2's d_1 (a GEMM with the images) and its blocks' shares of the upper layers."""
        R, N = state.J_in.shape[:2]
        n_out = state.J_out.shape[1]
        self.first.weight_gradient(self.d_first, out=self.grads.J_in.view(R * N, -1))
        upper = self.partial_J.sum(dim=1)  # [R, L-1, side, side], summed in a fixed order
        self.grads.J_mid.copy_(upper[:, :-1, :N, :N].transpose(0, 1))
        self.grads.J_out.copy_(upper[:, -1, :n_out, :N])

    @staticmethod
    def _inverse(energies: Tensor) -> Tensor:
        """1/E, and 0 where E == 0 (a satisfied layer exerts no force), as in TorchForces."""
        return torch.reciprocal(energies).nan_to_num_(posinf=0.0)

    @torch.no_grad()
    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]:
        energies = self._energies(state)
        if not need_forces:
            return energies, None
        torch.ops.tdlm_triton.layer_forces_(self.fields, state.S, state.J_mid, state.J_out, self.labels_t,
                                            self._inverse(energies), self.grads.S, self.d_first, self.partial_J)
        self._weight_gradients(state)
        return energies, self.grads

    @torch.no_grad()
    def step_spins(self, state: TdlmState, velocity: Tensor, step: SpinStep) -> TdlmState:
        """One Langevin step of the spins S and their ``velocity`` in place, from the forces at
        ``state``; returns the gradients, whose J parts are those at ``state`` (S's is not written)."""
        energies = self._energies(state)
        torch.ops.tdlm_triton.layer_forces_step_(self.fields, state.S, state.J_mid, state.J_out, self.labels_t,
                                                 self._inverse(energies), velocity, step.coefficients, step.stream,
                                                 self.d_first, self.partial_J, step.paper)
        self._weight_gradients(state)
        return self.grads
