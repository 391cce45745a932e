"""The TDLM Hamiltonian of Appendix B and its forces, in torch.

H = sum_{l=1..L} E_l,  E_l = || S_l - tanh(J_l S_{l-1}) ||_F  (a norm over images and neurons,
not squared), with S_0 the training images and S_L the labels held fixed. Every replica is an
independent system, so energies are reported per replica and per layer, [R, L].

For one layer, with h = J_l S_{l-1}, th = tanh(h), r = S_l - th and g = r / E_l:
    dE_l/dS_l = g,   dE_l/dS_{l-1} = J_l^T d,   dE_l/dJ_l = d S_{l-1}^T,   d = g (th^2 - 1),
with the subgradient g = 0 at E_l = 0 (a satisfied layer exerts no force, and no NaN).

Three implementations share one interface, a callable ``forces(state, need_forces)`` returning
the energies and dH/dx: `TorchForces` (this closed form in batched torch operations, any
device), `AutogradForces` (the reference, through torch.autograd) and the compiled CPU kernels
(`tdlm_lightning.physics.native_forces.NativeForces`).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor

from tdlm_lightning.physics.state import TdlmState

__all__ = ["AutogradForces", "DenseFirstLayer", "Forces", "TorchForces", "reference_layer_energies"]

CONSTANT_PIXEL_SHARE = 0.1
"""Split off the images' constant pixels when at least this share of them is constant."""


class Forces(Protocol):
    """Energies [R, L] and, with ``need_forces``, dH/dx of every state tensor (None otherwise).

    The gradients live in buffers the next call overwrites: a caller that keeps them copies them.
    """

    grads: TdlmState

    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]: ...


def empty_grads(state: TdlmState) -> TdlmState:
    """Gradient buffers shaped like ``state``."""
    return TdlmState(*(torch.empty_like(t, memory_format=torch.contiguous_format) for t in state))


def reference_layer_energies(state: TdlmState, images: Tensor, labels: Tensor) -> Tensor:
    """Energies [R, L] written layer by layer, straight from Appendix B (for autograd and tests)."""
    R = state.J_in.shape[0]
    spins = [images.T.expand(R, -1, -1), *state.spin_layers(), labels.T.expand(R, -1, -1)]
    energies = []
    for l, J in enumerate(state.weight_layers(), start=1):
        residual = spins[l] - torch.tanh(J @ spins[l - 1])
        # vector_norm's backward takes the subgradient 0 at a zero residual (no NaN).
        energies.append(torch.linalg.vector_norm(residual, dim=(1, 2)))
    return torch.stack(energies, dim=1)


class AutogradForces:
    """dH/dx through torch.autograd on `reference_layer_energies` (the reference implementation)."""

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor, grads: TdlmState | None = None) -> None:
        self.images, self.labels = images, labels
        self.grads = empty_grads(state) if grads is None else grads

    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]:
        if not need_forces:
            with torch.no_grad():
                return reference_layer_energies(state, self.images, self.labels), None
        with torch.enable_grad():
            leaves = TdlmState(*(t.detach().requires_grad_(True) for t in state))
            energies = reference_layer_energies(leaves, self.images, self.labels)
            grads = torch.autograd.grad(energies.sum(), leaves, allow_unused=True)
        for buffer, g in zip(self.grads, grads):
            buffer.zero_() if g is None else buffer.copy_(g)
        return energies.detach(), self.grads


class DenseFirstLayer:
    """The first layer's two products with the images as GEMMs, over all replicas at once.

    Where enough pixels are constant (MNIST's border: ~40% of the 784 for 0s and 1s), a pixel
    with the same value c_k in every image contributes c_k J_ik to every field and c_k sum_mu
    d_i,mu to dE/dJ_ik, so the GEMMs run over the varying pixels only.
    """

    def __init__(self, images: Tensor, width: int) -> None:
        constant = (images == images[:1]).all(dim=0)
        self.images = images
        self.varying: Tensor | None = None
        if constant.sum() >= CONSTANT_PIXEL_SHARE * images.shape[1]:
            self.varying = (~constant).nonzero().squeeze(1)
            self.varying_t = images[:, self.varying].T.contiguous()          # [n_varying, M]
            self.varying_images = images[:, self.varying].contiguous()       # [M, n_varying]
            self.constant_values = torch.where(constant, images[0], 0.0)     # c_k, 0 where varying
            self.j_varying = images.new_empty(width, self.varying.numel())
        self.images_t = images.T.contiguous() if self.varying is None else None

    def fields(self, J: Tensor, out: Tensor) -> Tensor:
        """J S_0^T, [R N, M], into ``out``; J is [R N, N0]."""
        if self.varying is None:
            return torch.mm(J, self.images_t, out=out)
        bias = torch.mv(J, self.constant_values)
        torch.index_select(J, 1, self.varying, out=self.j_varying)
        return torch.addmm(bias.unsqueeze(1), self.j_varying, self.varying_t, out=out)

    def weight_gradient(self, d: Tensor, out: Tensor) -> None:
        """d S_0, [R N, N0], into ``out``; d is [R N, M]."""
        if self.varying is None:
            torch.mm(d, self.images, out=out)
            return
        torch.outer(d.sum(dim=1), self.constant_values, out=out)
        out.index_copy_(1, self.varying, d @ self.varying_images)


class TorchForces:
    """The closed-form forces in batched torch operations (about twenty kernels a call, any device).

    The residuals are built in place in the dE/dS buffer, which they become after scaling by 1/E,
    and the tanh buffers become d; every d is formed before dE/dS gains the down-terms J^T d.
    """

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor, grads: TdlmState | None = None) -> None:
        S = state.S
        n_hidden, R, N, M = S.shape
        self.grads = empty_grads(state) if grads is None else grads
        self.first = DenseFirstLayer(images, R * N)
        self.labels_t = labels.T.contiguous()
        self.th_in = S.new_empty(R * N, M)
        self.th_mid = S.new_empty((n_hidden - 1) * R, N, M)
        self.th_out = S.new_empty(R, labels.shape[1], M)
        self.r_out = S.new_empty(R, labels.shape[1], M)
        self.norms = S.new_empty(n_hidden + 1, R)

    @torch.no_grad()
    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]:
        S, J_in, J_mid, J_out = state
        n_hidden, R, N, M = S.shape
        grad_S = self.grads.S
        th_in = self.first.fields(J_in.reshape(R * N, -1), out=self.th_in).tanh_().view(R, N, M)
        x_mid, j_mid = S[:-1].reshape(-1, N, M), J_mid.reshape(-1, N, N)
        th_mid = torch.bmm(j_mid, x_mid, out=self.th_mid).tanh_()
        th_out = torch.bmm(J_out, S[-1], out=self.th_out).tanh_()
        g_mid = grad_S[1:].view(-1, N, M)
        torch.sub(S[0], th_in, out=grad_S[0])
        torch.sub(S[1:].reshape(-1, N, M), th_mid, out=g_mid)
        r_out = torch.sub(self.labels_t, th_out, out=self.r_out)
        torch.linalg.vector_norm(grad_S.view(n_hidden, R, -1), dim=2, out=self.norms[:-1])
        torch.linalg.vector_norm(r_out.view(R, -1), dim=1, out=self.norms[-1])
        energies = self.norms.T.clone()
        if not need_forces:
            return energies, None
        # 1/E, and 0 where E == 0 (1/0 = inf -> 0; a residual so small that 1/E overflows gets 0 too).
        inverse = torch.reciprocal(self.norms).nan_to_num_(posinf=0.0)
        grad_S.mul_(inverse[:-1, :, None, None])
        r_out.mul_(inverse[-1][:, None, None])
        for th, g in ((th_in, grad_S[0]), (th_mid, g_mid), (th_out, r_out)):
            th.mul_(th).sub_(1).mul_(g)  # d = g (th^2 - 1), in the tanh buffer
        self.first.weight_gradient(th_in.view(R * N, M), out=self.grads.J_in.view(R * N, -1))
        torch.bmm(th_mid, x_mid.transpose(1, 2), out=self.grads.J_mid.view(-1, N, N))
        torch.bmm(th_out, S[-1].transpose(1, 2), out=self.grads.J_out)
        grad_S[:-1].view(-1, N, M).baddbmm_(j_mid.transpose(1, 2), th_mid)
        grad_S[-1].baddbmm_(J_out.transpose(1, 2), th_out)
        return energies, self.grads
