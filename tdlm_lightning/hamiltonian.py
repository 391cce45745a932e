"""The TDLM Hamiltonian of Appendix B and its forces.

H = sum_{l=1..L} E_l,  E_l = || S_l - tanh(S_{l-1} J_l^T) ||_F  (a norm over mu and i, not squared),
with S_0 the training images and S_L the labels held fixed. Every replica is an independent
system, so energies are reported per replica and per layer.

The state is held packed, layer-major, so that all hidden-to-hidden layers are one batched
matrix product and the first layer's product with the shared images is one call over all
replicas (a large GEMM, or on CPU gathers over the images' marked pixels, `marked_pixels`):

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

from tdlm_lightning import native
from tdlm_lightning.force_tail import scale_and_derive_
from tdlm_lightning.marked_pixels import MarkedPixels, verified_marked_kernel
from tdlm_lightning.optim.packing import packed_empty_like
from tdlm_lightning.upper_layers import ALIGNMENT, UpperLayers, verified_upper_kernel


class TdlmState(NamedTuple):
    """The free variables of a TDLM, packed layer-major (see module docstring)."""

    S: Tensor
    J_in: Tensor
    J_mid: Tensor
    J_out: Tensor

    def spin_layers(self) -> list[Tensor]:
        """S_1..S_{L-1}, each [R, M, N] (views)."""
        return list(self.S.unbind(0))

    def weight_layers(self) -> list[Tensor]:
        """J_1..J_L, each [R, N_l, N_{l-1}] (views)."""
        return [self.J_in, *self.J_mid.unbind(0), self.J_out]


CONSTANT_PIXEL_SHARE = 0.1
"""Split off the images' constant pixels when at least this share of them is constant."""

PRODUCTS_MIN_LAYER = 1 << 16
"""On CPU, layers of at least this many numbers (R*M*N) form their down-terms by bmm + add_."""


class ForceBuffers:
    """Preallocated gradients and per-layer temporaries for `analytic_forces` (no allocation per call).

    They also hold the images in the form the first layer's two products use:
    - on CPU, for two-valued images whose rarer value is rare (binarised MNIST), the lists of
      each image's marked pixels, for the compiled gathers of `marked_pixels` (a few times
      faster than the GEMMs; float round-off apart from them, see that module);
    - else, where enough pixels are constant, the images split into their varying and constant
      pixels: a pixel with the same value c_k in every training image (MNIST's border: ~40% of
      the 784 for 0s and 1s) contributes c_k J_ik to every field and c_k sum_mu d_mu,i to
      dE/dJ_ik, so the GEMMs run over the varying pixels only, plus a matrix-vector product and
      an outer product (the same sums in another order);
    - else the images as they are.

    The gradients in `grads` are overwritten by every call that uses these buffers, so a caller
    that keeps the forces of an earlier state must copy them.
    """

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor) -> None:
        S, J_in, J_mid, J_out = state
        n_hidden, R, M, N = S.shape
        like = dict(dtype=S.dtype, device=S.device)
        self.key = self._key(state, images, labels)
        self.grads = TdlmState(*packed_empty_like(list(state)))  # back to back, as the machine packs its state
        constant = (images == images[:1]).all(dim=0)
        kernel = verified_marked_kernel() if S.device.type == "cpu" else None
        # J_1^T for the gathers in dE/dS, which holds nothing until layer 1's residual is written
        # after the fields: no buffer of its own where it is large enough.
        self.marked = MarkedPixels.of(images, constant, R * N, kernel, free=self.grads.S)
        if self.marked is None:
            self.th_in = torch.empty(M, R * N, **like)         # tanh fields of layer 1, [M, R, N] flat
        else:  # with the zero row and room the kernel's gathers of d need
            self.th_in_storage, self.th_in = self.marked.source_rows()
        upper = verified_upper_kernel()
        self.upper: UpperLayers | None = upper if upper is not None and upper.accepts(S, labels) else None
        if self.upper is None:
            self.th_mid = torch.empty(J_mid.shape[0] * R, M, N, **like)
            self.products = self._products_scratch(S)
            self.th_out = torch.empty(R, M, labels.shape[1], **like)
            self.r_out = torch.empty(R, M, labels.shape[1], **like)  # the last residual (S_L is not free)
        else:
            self.upper_scratch = self._upper_scratch(S, labels)
        self.norms = torch.empty(n_hidden + 1, R, **like)       # E_l, layer-major
        self.inverse = torch.empty(n_hidden + 1, R, **like)
        self.minus_one = torch.full((), -1.0, **like)
        self.varying: Tensor | None = None  # indices of the varying pixels, when split for the GEMMs
        if self.marked is not None:
            self.bias, self.d_sum, self.d_unmarked = (torch.empty(R * N, **like) for _ in range(3))
        elif constant.sum() >= CONSTANT_PIXEL_SHARE * images.shape[1]:
            self.varying = (~constant).nonzero().squeeze(1)
            self.images_varying = images[:, self.varying].contiguous()
            self.constant_values = torch.where(constant, images[0], 0.0).to(**like)  # c_k, 0 where varying
            self.j_varying = torch.empty(R * N, self.varying.numel(), **like)
            self.grad_varying = torch.empty(R * N, self.varying.numel(), **like)
            self.bias = torch.empty(R * N, **like)              # sum_k c_k J_ik
            self.d_sum = torch.empty(R * N, **like)             # sum_mu d_mu,i

    @property
    def first_layer_path(self) -> str:
        """How the first layer's two products run: "marked-pixel gathers" (roundings of their own),
        "GEMMs over the varying pixels" or "GEMMs"."""
        if self.marked is not None:
            return "marked-pixel gathers"
        return "GEMMs" if self.varying is None else "GEMMs over the varying pixels"

    @property
    def upper_layers_path(self) -> str:
        """How layer 1's tanh and what follows it, and layers 2..L, run: "compiled per replica, from
        layer 1's tanh" (`upper_layers`, roundings of its own) or "batched torch kernels"."""
        return "batched torch kernels" if self.upper is None else "compiled per replica, from layer 1's tanh"

    def _upper_scratch(self, S: Tensor, labels: Tensor) -> Tensor:
        """Bytes for `upper_layers` on as many threads as kernels have now (at most one per replica;
        fewer run if they later have more): the first layer's tanh buffer, spent before the upper
        layers run, where it is large enough, else a buffer of its own."""
        R, M, N = S.shape[1:]
        need = min(R, native.kernel_threads()) * self.upper.scratch_bytes(S.dtype, M, N, labels.shape[1])
        first = self.th_in if self.marked is None else self.th_in_storage
        if first.numel() * first.element_size() >= need and first.data_ptr() % ALIGNMENT == 0:
            return first.view(-1).view(torch.uint8)
        return torch.empty(need, dtype=torch.uint8, device=S.device)

    def _products_scratch(self, S: Tensor) -> Tensor | None:
        """Where the down-terms d J are formed before they are added (`add_batched_products_`):
        on CPU, for layers of at least PRODUCTS_MIN_LAYER numbers, the first layer's tanh buffer
        (spent by then; one layer, so the products go one layer at a time); else None: one
        `baddbmm_`, as fast for small layers (measured) and a single kernel on CUDA."""
        R, M, N = S.shape[1:]
        if S.device.type != "cpu" or R * M * N < PRODUCTS_MIN_LAYER:
            return None
        return self.th_in.view(R, M, N)

    @staticmethod
    def _key(state: TdlmState, images: Tensor, labels: Tensor) -> tuple:
        # The images' address and version: the constant-pixel split depends on their values.
        return (*(t.shape for t in state), images.shape, labels.shape, state.S.dtype, state.S.device,
                images.data_ptr(), images._version)

    def fits(self, state: TdlmState, images: Tensor, labels: Tensor) -> bool:
        """Whether these buffers have the shapes, dtype and device of this problem (and its images)."""
        return self.key == self._key(state, images, labels)

    def first_layer_fields(self, J_in: Tensor, images: Tensor) -> Tensor:
        """S_0 J_1^T for all replicas, [M, R*N], written into `th_in`."""
        J = J_in.reshape(-1, J_in.shape[-1])
        if self.marked is not None:
            self.marked.fields(J, self.bias, self.th_in)
            return self.th_in
        if self.varying is None:
            return torch.mm(images, J.T, out=self.th_in)
        torch.mv(J, self.constant_values, out=self.bias)
        torch.index_select(J, 1, self.varying, out=self.j_varying)
        return torch.addmm(self.bias, self.images_varying, self.j_varying.T, out=self.th_in)

    def first_layer_weight_gradient(self, d: Tensor, images: Tensor) -> None:
        """d^T S_0, [R*N, N0], written into the dE/dJ_1 buffer; d is [M, R*N]."""
        grad = self.grads.J_in.view(d.shape[1], -1)
        if self.marked is not None:
            self.marked.weight_gradient(d, self.d_sum, self.d_unmarked, grad)
            return
        if self.varying is None:
            torch.mm(d.T, images, out=grad)
            return
        torch.sum(d, dim=0, out=self.d_sum)
        torch.outer(self.d_sum, self.constant_values, out=grad)
        grad.index_copy_(1, self.varying, torch.mm(d.T, self.images_varying, out=self.grad_varying))


def layer_energies(state: TdlmState, images: Tensor, labels: Tensor) -> Tensor:
    """Per-replica, per-layer energies E_l, shape [R, L]."""
    return analytic_forces(state, images, labels, need_forces=False)[0]


@torch.no_grad()
def analytic_forces(
    state: TdlmState, images: Tensor, labels: Tensor, need_forces: bool = True, *, out: ForceBuffers | None = None
) -> tuple[Tensor, TdlmState | None]:
    """Energies [R, L] and the gradients dH/dx of every state tensor, in closed form.

    For one layer, with h = S_{l-1} J_l^T, th = tanh(h), r = S_l - th and g = r / E_l:
    dE_l/dS_l = g,  dE_l/dS_{l-1} = d J_l,  dE_l/dJ_l = d^T S_{l-1}  with d = g (th^2 - 1).
    At E_l = 0 exactly the subgradient g = 0 is taken (a satisfied layer exerts no force, no NaN).
    With `out` every result except the (fresh) energies is written into its buffers; about 20
    kernels per call, the first layer's product with the shared images one call over replicas
    (gathers over the images' marked pixels, or a GEMM over their varying pixels: `ForceBuffers`).
    """
    if out is None or not out.fits(state, images, labels):
        out = ForceBuffers(state, images, labels)
    S, J_in, J_mid, J_out = state
    n_hidden, R, M, N = S.shape
    n_mid = J_mid.shape[0]
    grad_S, _, grad_J_mid, grad_J_out = out.grads
    # The residuals r_1..r_{L-1} are built in place in grad_S, which they become after scaling.
    fields = out.first_layer_fields(J_in, images)
    if out.upper is not None:
        return _forces_with_upper_kernel(state, images, labels, need_forces, out, fields)
    th_in = torch.tanh_(fields).view(M, R, N)
    torch.sub(S[0], th_in.transpose(0, 1), out=grad_S[0])
    x_mid = S[:-1].reshape(n_mid * R, M, N)
    j_mid = J_mid.reshape(n_mid * R, N, N)
    th_mid = torch.tanh_(torch.bmm(x_mid, j_mid.transpose(1, 2), out=out.th_mid))
    g_mid = grad_S[1:].view(n_mid * R, M, N)
    torch.sub(S[1:].reshape(n_mid * R, M, N), th_mid, out=g_mid)
    x_last = S[-1]
    th_out = torch.tanh_(torch.bmm(x_last, J_out.transpose(1, 2), out=out.th_out))
    r_out = torch.sub(labels, th_out, out=out.r_out)

    torch.linalg.vector_norm(grad_S.view(n_hidden, R, M * N), dim=2, out=out.norms[:-1])
    torch.linalg.vector_norm(r_out.view(R, -1), dim=1, out=out.norms[-1])
    energies = out.norms.T.clone()
    if not need_forces:
        return energies, None
    # 1/E, and 0 where E == 0 (1/0 = inf -> 0; a residual so small that 1/E overflows gets 0 too).
    inverse = torch.reciprocal(out.norms, out=out.inverse).nan_to_num_(posinf=0.0)

    # Per layer g = r / E over r, then d = g (th^2 - 1) over th (one compiled pass where
    # available, `force_tail`); every d is formed before grad_S gains its down-terms.
    one = out.minus_one
    scale_and_derive_(grad_S[0], th_in.transpose(0, 1), inverse[0], one)
    out.first_layer_weight_gradient(th_in.view(M, R * N), images)
    scale_and_derive_(g_mid, th_mid, inverse[1:-1].reshape(-1), one)
    torch.bmm(th_mid.transpose(1, 2), x_mid, out=grad_J_mid.view(n_mid * R, N, N))
    scale_and_derive_(r_out, th_out, inverse[-1], one)
    torch.bmm(th_out.transpose(1, 2), x_last, out=grad_J_out)
    # The down-terms d J last: d_1 is spent, so its buffer may hold the products (ForceBuffers).
    add_batched_products_(grad_S[:-1].view(n_mid * R, M, N), th_mid, j_mid, out.products)
    add_batched_products_(grad_S[-1], th_out, J_out, out.products)
    return energies, out.grads


def _forces_with_upper_kernel(state: TdlmState, images: Tensor, labels: Tensor, need_forces: bool,
                              out: ForceBuffers, fields: Tensor) -> tuple[Tensor, TdlmState | None]:
    """The rest of `analytic_forces` once layer 1's fields are in `fields` ([M, R*N]): layer 1's
    tanh, residual, energy and elementwise tail by the compiled `upper_layers` kernel, its weight
    gradient, then layers 2..L by the same kernel (which adds layer 2's down-terms to dE/dS_1)."""
    out.upper.first_layer(state.S, fields, out.grads.S, out.norms, need_forces)
    if need_forces:
        out.first_layer_weight_gradient(fields, images)
    out.upper(state, labels, out.grads, out.norms, out.upper_scratch, need_forces)  # the fields are spent
    return out.norms.T.clone(), out.grads if need_forces else None


def add_batched_products_(target: Tensor, a: Tensor, b: Tensor, scratch: Tensor | None) -> None:
    """target += a @ b for [B, m, n] = [B, m, k] @ [B, k, n], as `baddbmm_` does.

    With a `scratch` [b, m, n], bmm into it and then add_, b batches at a time: on CPU, MKL's
    accumulating (beta = 1) product is slow for large thin matrices (at the issue's size 1.11
    against 0.78 ms for the hidden layers in chunks of one layer, 127 against 42 us for the
    last layer), with the same numbers there. Without, `baddbmm_` itself.
    """
    if scratch is None:
        target.baddbmm_(a, b)
        return
    if scratch.shape[1:] != target.shape[1:]:
        raise ValueError(f"scratch of shape {list(scratch.shape)} cannot hold [{target.shape[1]}, "
                         f"{target.shape[2]}] products")
    per_chunk = scratch.shape[0]
    for start in range(0, target.shape[0], per_chunk):
        stop = min(start + per_chunk, target.shape[0])
        target[start:stop].add_(torch.bmm(a[start:stop], b[start:stop], out=scratch[: stop - start]))


def reference_layer_energies(state: TdlmState, images: Tensor, labels: Tensor) -> Tensor:
    """Energies [R, L] written layer by layer, straight from Appendix B (for autograd and tests)."""
    R = state.J_in.shape[0]
    spins = [images.expand(R, -1, -1), *state.spin_layers(), labels.expand(R, -1, -1)]
    energies = []
    for l, J in enumerate(state.weight_layers(), start=1):
        residual = spins[l] - torch.tanh(spins[l - 1] @ J.transpose(1, 2))
        # vector_norm's backward takes the subgradient 0 at a zero residual (no NaN).
        energies.append(torch.linalg.vector_norm(residual, dim=(1, 2)))
    return torch.stack(energies, dim=1)


def autograd_forces(
    state: TdlmState, images: Tensor, labels: Tensor, need_forces: bool = True, *, out: ForceBuffers | None = None
) -> tuple[Tensor, TdlmState | None]:
    """Energies [R, L] and dH/dx through torch.autograd (the reference implementation).

    With `out` the gradients are copied into `out.grads`, as `analytic_forces` writes them.
    """
    if not need_forces:
        with torch.no_grad():
            return reference_layer_energies(state, images, labels), None
    with torch.enable_grad():
        leaves = TdlmState(*(t.detach().requires_grad_(True) for t in state))
        energies = reference_layer_energies(leaves, images, labels)
        grads = torch.autograd.grad(energies.sum(), leaves, allow_unused=True)
    grads = TdlmState(*(torch.zeros_like(t) if g is None else g for t, g in zip(state, grads)))
    if out is not None and out.fits(state, images, labels):
        for buffer, g in zip(out.grads, grads):
            buffer.copy_(g)
        grads = out.grads
    return energies.detach(), grads


FORCE_PATHS = {"analytic": analytic_forces, "autograd": autograd_forces}
