"""The forces of `physics.hamiltonian` on the compiled CPU kernels: ``torch.ops.tdlm.layer_forces``
for every layer's elementwise work and its small products, after the first layer's fields as
GEMMs; for two-valued, mostly-unmarked images (binarised MNIST) ``torch.ops.tdlm.marked_forces``,
the same kernel between the first layer's products as sums over marked pixels, in one call.

The same interface and physics as `physics.hamiltonian.TorchForces`, with roundings of its own
(its tanh, sums in a fixed order): results agree with autograd to float round-off and are the
same on every CPU and for any thread count.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from tdlm_lightning.kernels import build
from tdlm_lightning.physics.hamiltonian import DenseFirstLayer, empty_grads
from tdlm_lightning.physics.state import TdlmState

__all__ = ["MAX_MARKED_SHARE", "MarkedImages", "NativeForces", "marked_images"]

MAX_MARKED_SHARE = 0.35
"""Above this share of marked pixels the dense products are cheaper than the sums over marks."""
SIMD_PAD = 8
"""The rows the marked-pixel sums gather are padded to a multiple of this many values."""


class MarkedImages(NamedTuple):
    """Two-valued images as S_0 = pixel_base + scale * B, with B's marks as lists both ways."""

    pixel_base: Tensor      # [N0]: a constant pixel's value, else the unmarked value
    scale: float            # marked value - unmarked value
    image_offsets: Tensor   # int64 [M + 1]: image mu's marked pixels are image_pixels[off[mu]:off[mu+1]]
    image_pixels: Tensor    # int32
    pixel_offsets: Tensor   # int64 [N0 + 1]: pixel k is marked in pixel_images[off[k]:off[k+1]]
    pixel_images: Tensor    # int32


def _csr(marks: Tensor) -> tuple[Tensor, Tensor]:
    """Row offsets and column indices of a 0/1 matrix's ones, row by row in increasing column order."""
    rows, cols = marks.nonzero(as_tuple=True)
    offsets = torch.zeros(marks.shape[0] + 1, dtype=torch.int64)
    offsets[1:] = torch.bincount(rows, minlength=marks.shape[0]).cumsum(0)
    return offsets, cols.to(torch.int32)


def marked_images(images: Tensor) -> MarkedImages | None:
    """The marks of two-valued CPU images whose rarer value (over varying pixels) is rare enough, else None."""
    if images.device.type != "cpu":
        return None
    values = torch.unique(images)
    if values.numel() != 2:
        return None
    constant = (images == images[:1]).all(dim=0)
    varying = images[:, ~constant]
    if varying.numel() == 0:
        return None
    low, high = values.tolist()
    share_high = (varying == high).float().mean().item()
    marked, unmarked = (high, low) if share_high <= 0.5 else (low, high)
    if min(share_high, 1 - share_high) > MAX_MARKED_SHARE:
        return None
    marks = (images == marked) & ~constant
    pixel_base = torch.where(constant, images[0], torch.full_like(images[0], unmarked))
    image_offsets, image_pixels = _csr(marks)
    pixel_offsets, pixel_images = _csr(marks.T)
    return MarkedImages(pixel_base, marked - unmarked, image_offsets, image_pixels, pixel_offsets, pixel_images)


class NativeForces:
    """The forces of `physics.hamiltonian` on the compiled kernels (CPU, float32 or float64)."""

    def __init__(self, state: TdlmState, images: Tensor, labels: Tensor, grads: TdlmState | None = None) -> None:
        build.load()
        S = state.S
        n_hidden, R, N, M = S.shape
        self.grads = empty_grads(state) if grads is None else grads
        self.marked = marked_images(images)
        self.dense = DenseFirstLayer(images, R * N) if self.marked is None else None
        self.labels_t = labels.T.contiguous()
        self.fields = S.new_empty(R * N, M)
        self.scratch = S.new_empty(R, max(N, labels.shape[1]) + labels.shape[1], M)
        self.norms = S.new_empty(n_hidden + 1, R)
        if self.marked is not None:
            # J_1^T and d_1^T, whose rows the sums over marked pixels gather: whole vectors of
            # SIMD_PAD values (the columns past R N are never used)
            padded = -(-R * N // SIMD_PAD) * SIMD_PAD
            self.weights_t = S.new_zeros(images.shape[1], padded)
            self.d_t = S.new_zeros(M, padded)

    @property
    def first_layer_path(self) -> str:
        """How the first layer's products run: "marked-pixel sums" or dense GEMMs."""
        return "marked-pixel sums" if self.marked is not None else "GEMMs"

    def __call__(self, state: TdlmState, need_forces: bool = True) -> tuple[Tensor, TdlmState | None]:
        if torch.is_grad_enabled():  # (the MD loop runs without: there no_grad's Python is saved)
            with torch.no_grad():
                return self(state, need_forces)
        S, J_in, J_mid, J_out = state
        g = self.grads
        if self.marked is not None:  # one compiled call
            m = self.marked
            energies = torch.ops.tdlm.marked_forces(
                S, J_in, J_mid, J_out, self.labels_t, m.image_offsets, m.image_pixels, m.pixel_offsets,
                m.pixel_images, m.pixel_base, m.scale, self.weights_t, self.fields, self.d_t, self.scratch, self.norms,
                g.S, g.J_in, g.J_mid, g.J_out, need_forces)
            return energies, g if need_forces else None
        R, N = S.shape[1], S.shape[2]
        self.dense.fields(J_in.reshape(R * N, -1), out=self.fields)
        torch.ops.tdlm.layer_forces(S, J_mid, J_out, self.labels_t, self.fields, g.S, g.J_mid, g.J_out,
                                    self.scratch, self.norms, need_forces)
        energies = self.norms.T.clone()
        if not need_forces:
            return energies, None
        self.dense.weight_gradient(self.fields, out=g.J_in.view(R * N, -1))  # the kernel left d_1 in the fields
        return energies, g
