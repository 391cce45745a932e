"""The first layer's products with the images on bf16 tensor cores, where that is exact enough.

`SplitFirstLayer` has `DenseFirstLayer`'s interface and runs the two products in
`tdlm_lightning.kernels.triton_first_layer`: J or d split in three bf16 pieces, each product of
a piece with a pixel exact, float32 accumulation. That needs float32 tensors, images exact in
bfloat16 (+/-1, 0/1, ...), and Triton on a CUDA device with bf16 tensor cores (compute
capability 8.0+) or its interpreter; `first_layer` picks it there and `DenseFirstLayer` elsewhere.
"""

from __future__ import annotations

import torch
from torch import Tensor

from tdlm_lightning.kernels import triton_support
from tdlm_lightning.physics.hamiltonian import DenseFirstLayer

__all__ = ["SplitFirstLayer", "first_layer"]


def _padded(n: int, side: int) -> int:
    return -(-max(n, 1) // side) * side


class SplitFirstLayer:
    """J S_0^T and d S_0 from packed bf16 images, the constant pixels split off (as `DenseFirstLayer`)."""

    @staticmethod
    def problem(images: Tensor) -> str | None:
        """Why the split cannot serve these images here, or None when it can."""
        if images.dtype != torch.float32:
            return f"it serves float32 runs, not {images.dtype} (those keep their own GEMMs)"
        reason = triton_support.problem(images.device)
        if reason is not None:
            return reason
        if images.device.type == "cuda" and torch.cuda.get_device_capability(images.device) < (8, 0):
            return "bf16 tensor cores need compute capability 8.0 or newer"
        inexact = ~(torch.isfinite(images) & (images.bfloat16().float() == images))
        if bool(inexact.any()):
            m, k = (int(i) for i in inexact.nonzero()[0])
            return (f"the images must be exact in bfloat16 (+/-1 or 0/1 pixels); image {m}, pixel {k} "
                    f"is {images[m, k].item():g}")
        return None

    def __init__(self, images: Tensor) -> None:
        reason = self.problem(images)
        if reason is not None:
            raise ValueError(f"SplitFirstLayer: {reason}")
        from tdlm_lightning.kernels import triton_first_layer  # registers the ops; imports triton

        pad = triton_first_layer.PAD
        n_images, self.n_input = images.shape
        constant = (images == images[:1]).all(dim=0)
        varying = (~constant).nonzero().squeeze(1)
        self.n_varying = varying.numel()
        fixed = constant.nonzero().squeeze(1)
        self.n_constant = fixed.numel()
        # At least one element each, so that no kernel argument is an empty tensor.
        self.constant = torch.zeros(max(self.n_constant, 1), dtype=torch.int32, device=images.device)
        self.constant[: self.n_constant] = fixed
        self.values = images.new_zeros(self.constant.numel())
        self.values[: self.n_constant] = images[0, fixed]
        self.pixels = torch.zeros(_padded(self.n_varying, pad), dtype=torch.int32, device=images.device)
        self.pixels[: self.n_varying] = varying
        packed = images.new_zeros(_padded(n_images, pad), self.pixels.numel(), dtype=torch.bfloat16)
        packed[:n_images, : self.n_varying] = images[:, varying]
        self.images = packed                            # [M, varying], for d S_0
        self.images_t = packed.T.contiguous()           # [varying, M], for J S_0^T
        self.n_images = n_images

    def fields(self, J: Tensor, out: Tensor) -> Tensor:
        """J S_0^T, [R N, M], into ``out``; J is [R N, N0]."""
        self._check("fields", "J", J, out, self.n_input, self.n_images)
        torch.ops.tdlm_triton.split_fields_(J, self.images_t, self.pixels, self.constant, self.values, out,
                                            self.n_varying, self.n_constant)
        return out

    def weight_gradient(self, d: Tensor, out: Tensor) -> None:
        """d S_0, [R N, N0], into ``out``; d is [R N, M]."""
        self._check("weight_gradient", "d", d, out, self.n_images, self.n_input)
        torch.ops.tdlm_triton.split_weight_gradient_(d, self.images, self.pixels, self.constant, self.values, out,
                                                     self.n_varying, self.n_constant)

    def _check(self, method: str, name: str, x: Tensor, out: Tensor, columns: int, out_columns: int) -> None:
        if x.dim() != 2 or x.shape[1] != columns or out.shape != (x.shape[0], out_columns):
            raise ValueError(f"SplitFirstLayer.{method}: {name} {tuple(x.shape)} and out {tuple(out.shape)} do not "
                             f"fit the images' N0 = {self.n_input}, M = {self.n_images}")


def first_layer(images: Tensor, width: int) -> SplitFirstLayer | DenseFirstLayer:
    """The split products where `SplitFirstLayer.problem` finds none, else the float32/64 GEMMs
    (``width``: the rows of J, R N)."""
    return DenseFirstLayer(images, width) if SplitFirstLayer.problem(images) is not None else SplitFirstLayer(images)
