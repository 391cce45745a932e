"""A compiled one-pass Langevin step for CPU tensors (``fused_step.c``, built by `tdlm_lightning.native`).

The eager step is a dozen torch kernels, each a full pass over the state through memory; on
CPU at the benchmark's size that is a fifth of an MD step. The C kernel does the same
operations element by element in one pass, rounding as torch does, so it gives the same
numbers bit for bit; `LangevinOptimizer` checks that on this machine before it uses it.
``TDLM_NATIVE=0`` turns it off for every optimizer that does not ask for it.
"""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor

from tdlm_lightning import native

__all__ = ["SOURCE", "FusedStep", "StepParams"]

SOURCE = "optim/fused_step.c"
SCHEMES = {"baoa": 0, "paper": 1}
THERMOSTAT_NONE, THERMOSTAT_DAMP, THERMOSTAT_NOISE, THERMOSTAT_PHILOX = 0, 1, 2, 3
"""THERMOSTAT_PHILOX: the kernel makes the noise itself, from the philox stream (no buffer)."""
DTYPES = {torch.float32: 0, torch.float64: 1}
MIN_PER_THREAD = 1 << 16
"""Elements per extra thread below which the kernel stays on one thread (a thread start ~20 us)."""


class StepParams(ctypes.Structure):
    """The C struct ``step_params``: what one step does, per param group."""

    _fields_ = [("scheme", ctypes.c_int), ("thermostat", ctypes.c_int), ("walls", ctypes.c_int),
                ("kick", ctypes.c_double), ("drift", ctypes.c_double), ("damping", ctypes.c_double),
                ("low", ctypes.c_double), ("high", ctypes.c_double),
                ("lo_in", ctypes.c_double), ("hi_in", ctypes.c_double),
                ("noise_std", ctypes.c_double), ("noise_first", ctypes.c_uint64), ("noise_counter", ctypes.c_uint64),
                ("noise_key0", ctypes.c_uint32), ("noise_key1", ctypes.c_uint32)]


class FusedStep:
    """The loaded kernel: one call advances a flat (x, v) pair by a whole Langevin step."""

    def __init__(self, library: native.Library) -> None:
        self.path = library.path
        self._step = library.handle.tdlm_langevin_step
        self._step.restype = None
        self._step.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                               ctypes.c_long, ctypes.POINTER(StepParams), ctypes.c_int]

    @staticmethod
    def accepts(tensors: list[Tensor]) -> bool:
        """Whether the kernel can update these (x, v, grad[, noise]): contiguous CPU float32/64 alike."""
        first = tensors[0]
        return (first.device.type == "cpu" and first.dtype in DTYPES
                and all(t.dtype == first.dtype and t.device == first.device and t.is_contiguous()
                        and t.numel() == first.numel() for t in tensors))

    def __call__(self, x: Tensor, v: Tensor, grad: Tensor, noise: Tensor | None, params: StepParams) -> None:
        """x, v <- one step from grad (dE/dx) and noise (already scaled by its std), in place."""
        n = x.numel()
        threads = max(1, min(native.kernel_threads(), n // MIN_PER_THREAD))
        self._step(DTYPES[x.dtype], x.data_ptr(), v.data_ptr(), grad.data_ptr(),
                   None if noise is None else noise.data_ptr(), n, ctypes.byref(params), threads)
