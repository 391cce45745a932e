"""TritonForces: the closed-form forces with the hidden layers' passes fused (`kernels.triton_forces`).

Per step: the first layer's fields as a GEMM with the images (`DenseFirstLayer`), pass 1 (every
layer's squared residual norm per block of images), E_l = sqrt of their sum, pass 2 (dE/dS of
every hidden layer, d_1 and the blocks' shares of dE/dJ of the upper layers), and the first
layer's weight gradient as a GEMM with the images. Each pass reads the spins once, where the
torch path (`TorchForces`) makes about twenty passes. The same interface as `TorchForces`, on a
CUDA device (or on CPU under TRITON_INTERPRET=1); widths beyond `MAX_WIDTH` need `TorchForces`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from tdlm_lightning.kernels import triton_support
from tdlm_lightning.physics.hamiltonian import DenseFirstLayer, empty_grads
from tdlm_lightning.physics.state import TdlmState

__all__ = ["MAX_WIDTH", "TritonForces"]

MAX_WIDTH = 64
"""The widest layer whose N x N tiles fit a program's registers."""


class TritonForces:
    """dH/dx and the energies [R, L] from two fused Triton passes around the first layer's GEMMs."""

    @staticmethod
    def fits(state: TdlmState) -> bool:
        """Whether the widths fit the kernels' register tiles (else `TorchForces` serves)."""
        return max(state.S.shape[2], state.J_out.shape[1]) <= MAX_WIDTH

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor, grads: TdlmState | None = None) -> None:
        kernels = triton_support.kernels_forces()
        n_hidden, R, N, M = state.S.shape
        n_out = labels.shape[1]
        if not self.fits(state):
            raise ValueError(f"TritonForces: width {max(N, n_out)} is beyond its register tiles ({MAX_WIDTH}); "
                             "use TorchForces")
        S = state.S
        side, blocks = kernels.padded_width(max(N, n_out)), -(-M // kernels.BLOCK_IMAGES)
        self.grads = empty_grads(state) if grads is None else grads
        self.first = DenseFirstLayer(images, R * N)
        self.labels_t = labels.T.contiguous()
        self.fields = S.new_empty(R * N, M)
        self.d_first = S.new_empty(R * N, M)
        self.partial = S.new_empty(R, n_hidden + 1, blocks)
        self.partial_J = S.new_empty(R, blocks, n_hidden, side, side)

    @torch.no_grad()
    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]:
        S, J_in, J_mid, J_out = state
        n_hidden, R, N, M = S.shape
        n_out = J_out.shape[1]
        self.first.fields(J_in.reshape(R * N, -1), out=self.fields)
        torch.ops.tdlm_triton.layer_norms_(self.fields, S, J_mid, J_out, self.labels_t, self.partial)
        energies = self.partial.sum(dim=2).sqrt_()
        if not need_forces:
            return energies, None
        # 1/E, and 0 where E == 0 (a satisfied layer exerts no force), as in TorchForces.
        inverse = torch.reciprocal(energies).nan_to_num_(posinf=0.0)
        torch.ops.tdlm_triton.layer_forces_(self.fields, S, J_mid, J_out, self.labels_t, inverse, self.grads.S,
                                            self.d_first, self.partial_J)
        self.first.weight_gradient(self.d_first, out=self.grads.J_in.view(R * N, -1))
        upper = self.partial_J.sum(dim=1)  # [R, L-1, side, side], summed in a fixed order
        self.grads.J_mid.copy_(upper[:, :-1, :N, :N].transpose(0, 1))
        self.grads.J_out.copy_(upper[:, -1, :n_out, :N])
        return energies, self.grads
