"""The elementwise tail of a layer's force, g = r / E and d = (th^2 - 1) g, in one pass.

In `hamiltonian.analytic_forces` these are four torch kernels per layer, two passes each over
an array the size of the state; `force_tail.c` (built by `tdlm_lightning.native`) does them in
one pass with the same roundings. It is used only after a probe on this machine shows it
bit-identical to the eager kernels, so the forces, and every trajectory, are the same with it
and without it.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache

import torch
from torch import Tensor

from tdlm_lightning import native

__all__ = ["eager_scale_and_derive_", "scale_and_derive_", "tail_kernel_mismatch", "verified_tail_kernel"]

SOURCE = "force_tail.c"
DTYPES = {torch.float32: 0, torch.float64: 1}


def eager_scale_and_derive_(r: Tensor, th: Tensor, inverse: Tensor, minus_one: Tensor) -> None:
    """r <- r * inverse[o] in each block o of r [O, M, N]; then th <- (th^2 - 1) * r (th shaped like r)."""
    r.mul_(inverse.view(-1, 1, 1))
    torch.addcmul(minus_one, th, th, out=th).mul_(r)


class TailKernel:
    """The compiled `eager_scale_and_derive_` for CPU float32/64, r contiguous, th with unit inner stride."""

    def __init__(self, library: native.Library) -> None:
        self.path = library.path
        self._tail = library.handle.tdlm_force_tail
        self._tail.restype = None
        self._tail.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                               *(ctypes.c_long for _ in range(5))]

    @staticmethod
    def accepts(r: Tensor, th: Tensor, inverse: Tensor) -> bool:
        """Whether the kernel takes these tensors (else the eager kernels run)."""
        return (r.device.type == "cpu" and r.dtype in DTYPES and r.dim() == 3 and th.shape == r.shape
                and th.dtype == r.dtype == inverse.dtype and r.is_contiguous() and th.stride(2) == 1
                and inverse.is_contiguous() and inverse.numel() == r.shape[0])

    def __call__(self, r: Tensor, th: Tensor, inverse: Tensor) -> None:
        O, M, N = r.shape
        self._tail(DTYPES[r.dtype], r.data_ptr(), th.data_ptr(), inverse.data_ptr(), O, M, N,
                   th.stride(0), th.stride(1))


def tail_kernel_mismatch(kernel: TailKernel) -> str | None:
    """The first probe on which ``kernel`` and the eager kernels differ (None: bit-identical on all).

    Probes: odd sizes (vector tails), th contiguous and laid out [M, O, N] (the first layer's
    layout), a block with 1/E = 0 (a satisfied layer), both dtypes.
    """
    g = torch.Generator().manual_seed(0)
    for dtype in DTYPES:
        for transposed in (False, True):
            O, M, N = 3, 37, 5
            r = torch.randn(O, M, N, generator=g, dtype=dtype)
            th_storage = torch.rand(M, O, N, generator=g, dtype=dtype) * 2 - 1  # read as [O, M, N]
            inverse = torch.tensor([0.7, 0.0, 3.1], dtype=dtype)
            results = []
            for compiled in (False, True):
                rr, tt_storage = r.clone(), th_storage.clone()
                tt = tt_storage.transpose(0, 1) if transposed else tt_storage.view(O, M, N)
                if compiled:
                    kernel(rr, tt, inverse)
                else:
                    eager_scale_and_derive_(rr, tt, inverse, torch.full((), -1.0, dtype=dtype))
                results.append((rr, tt_storage))
            (r_eager, th_eager), (r_kernel, th_kernel) = results
            if not (torch.equal(r_eager, r_kernel) and torch.equal(th_eager, th_kernel)):
                return f"{dtype}, th {'[M, O, N]' if transposed else 'contiguous'}"
    return None


def verified_tail_kernel() -> TailKernel | None:
    """The compiled tail if native kernels are on (read at each call, as the fused step reads it),
    it builds, and it matches the eager kernels bit for bit."""
    return _checked_tail_kernel() if native.enabled() else None


@lru_cache(maxsize=1)
def _checked_tail_kernel() -> TailKernel | None:
    """Built, loaded and checked once per process."""
    return native.load_checked(SOURCE, TailKernel, tail_kernel_mismatch)


def scale_and_derive_(r: Tensor, th: Tensor, inverse: Tensor, minus_one: Tensor) -> None:
    """`eager_scale_and_derive_`, in one compiled pass where the verified kernel takes the tensors."""
    kernel = verified_tail_kernel()
    if kernel is not None and kernel.accepts(r, th, inverse):
        kernel(r, th, inverse)
    else:
        eager_scale_and_derive_(r, th, inverse, minus_one)
