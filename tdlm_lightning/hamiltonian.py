"""The TDLM Hamiltonian of Appendix B and its forces.

H = sum_{l=1..L} E_l,  E_l = || S_l - tanh(S_{l-1} J_l^T) ||_F  (a norm over mu and i, not squared),
with S_0 the training images and S_L the labels held fixed. Every replica is an independent
system, so energies are reported per replica and per layer.

The state is held packed, layer-major, so that all hidden-to-hidden layers are one batched
matrix product and the first layer's product with the shared images is one large GEMM:

    S      [L-1, R, M, N]     hidden spins S_1..S_{L-1}
    J_in   [R, N, N0]         J_1
    J_mid  [L-2, R, N, N]     J_2..J_{L-1}
    J_out  [R, N_L, N]        J_L

Two force paths share one interface: `analytic_forces` (closed form, one pass over the layers)
and `autograd_forces` (the reference, through torch.autograd).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class TdlmState(NamedTuple):
    """The free variables of a TDLM, packed layer-major (see module docstring)."""

    S: Tensor
    J_in: Tensor
    J_mid: Tensor
    J_out: Tensor


def _norm_and_inverse(residual_sq_sum: Tensor) -> tuple[Tensor, Tensor]:
    """E = sqrt(sum r^2) and 1/E, with 1/E := 0 where E == 0.

    A norm's gradient r/E has unit size however small r is, but is undefined at r = 0 exactly;
    there the subgradient 0 is taken, so a satisfied layer exerts no force (and gives no NaN).
    """
    energy = residual_sq_sum.sqrt()
    inverse = torch.where(energy > 0, energy.reciprocal(), torch.zeros_like(energy))
    return energy, inverse


def layer_energies(state: TdlmState, images: Tensor, labels: Tensor) -> Tensor:
    """Per-replica, per-layer energies E_l, shape [R, L]."""
    return analytic_forces(state, images, labels, need_forces=False)[0]


def analytic_forces(
    state: TdlmState, images: Tensor, labels: Tensor, need_forces: bool = True
) -> tuple[Tensor, TdlmState | None]:
    """Energies [R, L] and the gradients dH/dx of every state tensor, in closed form.

    For one layer, with h = S_{l-1} J_l^T, th = tanh(h), r = S_l - th and g = r / E_l:
    dE_l/dS_l = g,  dE_l/dS_{l-1} = -(g (1 - th^2)) J_l,  dE_l/dJ_l = -(g (1 - th^2))^T S_{l-1}.
    """
    S, J_in, J_mid, J_out = state
    n_hidden, R, M, N = S.shape
    n_input = images.shape[1]

    # Layer 1: one GEMM of the shared images against all replicas' J_1 -> fields [M, R, N].
    th1 = torch.tanh(images @ J_in.reshape(R * N, n_input).T).view(M, R, N)
    r1 = S[0].transpose(0, 1) - th1
    E1, inv1 = _norm_and_inverse(r1.square().sum(dim=(0, 2)))

    # Layers 2..L-1: one batched product over (layer, replica).
    n_mid = J_mid.shape[0]
    x_mid = S[:-1].reshape(n_mid * R, M, N)
    j_mid = J_mid.reshape(n_mid * R, N, N)
    th_mid = torch.tanh(torch.bmm(x_mid, j_mid.transpose(1, 2)))
    r_mid = S[1:].reshape(n_mid * R, M, N) - th_mid
    E_mid, inv_mid = _norm_and_inverse(r_mid.square().sum(dim=(1, 2)))

    # Layer L: the last hidden layer against the fixed labels.
    x_last = S[-1]
    th_last = torch.tanh(torch.bmm(x_last, J_out.transpose(1, 2)))
    r_last = labels.unsqueeze(0) - th_last
    E_last, inv_last = _norm_and_inverse(r_last.square().sum(dim=(1, 2)))

    energies = torch.cat([E1.unsqueeze(1), E_mid.view(n_mid, R).T, E_last.unsqueeze(1)], dim=1)
    if not need_forces:
        return energies, None

    g1 = r1 * inv1.view(1, R, 1)
    d1 = g1 * (1 - th1.square())
    grad_J_in = -(d1.reshape(M, R * N).T @ images).view(R, N, n_input)

    g_mid = r_mid * inv_mid.view(-1, 1, 1)
    d_mid = g_mid * (1 - th_mid.square())
    grad_J_mid = -torch.bmm(d_mid.transpose(1, 2), x_mid).view_as(J_mid)

    g_last = r_last * inv_last.view(R, 1, 1)
    d_last = g_last * (1 - th_last.square())
    grad_J_out = -torch.bmm(d_last.transpose(1, 2), x_last)

    grad_S = torch.empty_like(S)
    grad_S[0] = g1.transpose(0, 1)
    grad_S[1:] = g_mid.view(n_mid, R, M, N)
    grad_S[:-1] -= torch.bmm(d_mid, j_mid).view(n_mid, R, M, N)
    grad_S[-1] -= torch.bmm(d_last, J_out)
    return energies, TdlmState(grad_S, grad_J_in, grad_J_mid, grad_J_out)


def reference_layer_energies(state: TdlmState, images: Tensor, labels: Tensor) -> Tensor:
    """Energies [R, L] written layer by layer, straight from Appendix B (for autograd and tests)."""
    S, J_in, J_mid, J_out = state
    spins = [images.expand(S.shape[1], -1, -1), *S.unbind(0), labels.expand(S.shape[1], -1, -1)]
    weights = [J_in, *J_mid.unbind(0), J_out]
    energies = []
    for l, J in enumerate(weights, start=1):
        residual = spins[l] - torch.tanh(spins[l - 1] @ J.transpose(1, 2))
        # vector_norm's backward takes the subgradient 0 at a zero residual (no NaN).
        energies.append(torch.linalg.vector_norm(residual, dim=(1, 2)))
    return torch.stack(energies, dim=1)


def autograd_forces(
    state: TdlmState, images: Tensor, labels: Tensor, need_forces: bool = True
) -> tuple[Tensor, TdlmState | None]:
    """Energies [R, L] and dH/dx through torch.autograd (the reference implementation)."""
    if not need_forces:
        with torch.no_grad():
            return reference_layer_energies(state, images, labels), None
    with torch.enable_grad():
        leaves = TdlmState(*(t.detach().requires_grad_(True) for t in state))
        energies = reference_layer_energies(leaves, images, labels)
        grads = torch.autograd.grad(energies.sum(), leaves, allow_unused=True)
    grads = tuple(torch.zeros_like(t) if g is None else g for t, g in zip(state, grads))
    return energies.detach(), TdlmState(*grads)


FORCE_PATHS = {"analytic": analytic_forces, "autograd": autograd_forces}
