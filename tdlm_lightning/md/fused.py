"""The compiled one-pass Langevin step and the philox noise stream, on CPU and on CUDA.

On CPU they are ``torch.ops.tdlm`` ops from ``kernels/csrc/langevin_step.cpp``, built with the
other kernels by `tdlm_lightning.kernels.build`; on CUDA (and on CPU tensors under
``TRITON_INTERPRET=1``) the Triton kernels of `tdlm_lightning.kernels.triton_step`
(``torch.ops.tdlm_triton``). The eager step is a dozen torch kernels, each a full pass over the
state through memory; the compiled step does the same operations element by element in one
pass, rounding as torch's CPU kernels do, so it gives the eager CPU step's numbers bit for bit
(tests/test_fused_step.py, tests/test_triton_step.py), with the same noise stream on both.
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from tdlm_lightning.kernels import build, triton_support
from tdlm_lightning.md.philox import stream_words
from tdlm_lightning.md.walls import interior

__all__ = ["DTYPES", "available", "implementation", "langevin_step_", "philox_normal_", "philox_words", "problem",
           "step_coefficients"]

DTYPES = (torch.float32, torch.float64)
OPS = ("langevin_step_", "philox_normal_", "philox_words")


def implementation(device: torch.device | str) -> str:
    """Which kernels serve tensors on ``device``: "triton" on CUDA and under TRITON_INTERPRET=1, else "native"."""
    return "native" if torch.device(device).type == "cpu" and not triton_support.interpreted() else "triton"


@lru_cache(maxsize=1)
def _native_problem() -> str | None:
    try:
        build.load()
    except build.KernelBuildError as error:
        return str(error)
    missing = [op for op in OPS if not hasattr(torch.ops.tdlm, op)]
    return f"the kernels built but lack torch.ops.tdlm.{missing[0]}" if missing else None


def problem(device: torch.device | str = "cpu") -> str | None:
    """Why the compiled ops cannot run on ``device`` (the build's error, no triton), or None when they can."""
    if implementation(device) == "native":
        return _native_problem()
    return triton_support.problem(device)


def available(device: torch.device | str = "cpu") -> bool:
    """Whether the compiled ops run on ``device`` (building the CPU ones the first time)."""
    return problem(device) is None


@lru_cache(maxsize=256)
def step_coefficients(kick: float, drift: float, damping: float, std: float, bounds: tuple[float, float] | None,
                      dtype: torch.dtype, device: torch.device) -> Tensor:
    """The Triton step's coefficients in the tensors' precision, as the CPU op derives them."""
    low, high = (0.0, 1.0) if bounds is None else bounds
    lo_in, hi_in = interior(low, high, dtype)
    values = [kick, drift, damping, std, low, high, lo_in, hi_in, 0.5 / (high - low), -2.0 * (high - low)]
    return torch.tensor(values, dtype=dtype, device=device)


def langevin_step_(x: Tensor, v: Tensor, grad: Tensor, *, scheme: str, kick: float, drift: float,
                   damping: float, noise: Tensor | None = None, philox: tuple[int, int, int | None, int] | None = None,
                   noise_std: float = 0.0, bounds: tuple[float, float] | None = None,
                   stream: Tensor | None = None) -> None:
    """x, v <- one step in place (flat contiguous float32/64 tensors alike, on CPU or CUDA).

    kick = -dt/m, drift = the length of each drift (dt/2 for baoa, dt for paper), damping the
    thermostat's factor on v. The noise term is ``noise`` (already scaled), or values ``first``
    on of the philox stream's step ``counter`` times ``noise_std`` with ``philox`` = (key0, key1,
    counter, first), or none (damping only). On the Triton kernels ``stream`` may hold the
    stream's state on the device ([key0, key1, counter], `md.philox.PhiloxStream.words`); the
    kernel then reads key and counter there and only ``first`` of ``philox`` is used.
    """
    if implementation(x.device) == "native":
        torch.ops.tdlm.langevin_step_(x, v, grad, scheme=scheme, kick=kick, drift=drift, damping=damping, noise=noise,
                                      philox=None if philox is None else list(philox), noise_std=noise_std,
                                      bounds=None if bounds is None else list(bounds))
        return
    if scheme not in ("baoa", "paper"):
        raise RuntimeError(f"langevin_step_: scheme must be 'baoa' or 'paper', got {scheme!r}")
    if x.numel() and x.data_ptr() == v.data_ptr():
        raise RuntimeError("langevin_step_: x and v must not share memory")
    if bounds is not None and not (bounds[0] < bounds[1]):
        raise RuntimeError(f"langevin_step_: bounds must be [low, high] with low < high, got {bounds}")
    first = 0 if philox is None else philox[3]
    coefficients = step_coefficients(kick, drift, damping, noise_std, bounds, x.dtype, x.device)
    kernels = triton_support.kernels()
    if stream is None:
        stream = _stream_tensor(*(0, 0, 0, 0) if philox is None else philox, device=x.device)
    elif first < 0:
        raise RuntimeError(f"langevin_step_: first must be >= 0, got {first}")
    kernels.check_stream(stream, x.device, "langevin_step_")
    torch.ops.tdlm_triton.langevin_step_(x, v, grad, noise, coefficients, stream, first, scheme == "paper",
                                         bounds is not None, philox is not None, damping != 1.0)


def _stream_tensor(key0: int, key1: int, counter: int | None, first: int, device: torch.device) -> Tensor:
    """The stream state tensor of host-side words (after checking them)."""
    if not (0 <= key0 < 2**32 and 0 <= key1 < 2**32 and counter is not None and 0 <= counter < 2**64
            and first >= 0):
        raise RuntimeError(f"langevin_step_: philox key words must be 32-bit, the counter in [0, 2^64) and "
                           f"first >= 0, got {(key0, key1, counter, first)}")
    return stream_words((key0, key1), counter, device)


def philox_normal_(out: Tensor, first: int, counter: int | None, key: tuple[int, int], std: float = 1.0,
                   stream: Tensor | None = None) -> Tensor:
    """out (contiguous float32/64) <- values first .. of the philox stream's step ``counter``, times std
    (on the Triton kernels, ``stream`` may hold key and counter on the device, as for `langevin_step_`)."""
    if implementation(out.device) == "native":
        return torch.ops.tdlm.philox_normal_(out, first, counter, key[0], key[1], std)
    triton_support.kernels()
    if stream is None:
        stream = _stream_tensor(key[0], key[1], counter, first, out.device)
    torch.ops.tdlm_triton.philox_normal_(out, _std_tensor(std, out.dtype, out.device), stream, first)
    return out


@lru_cache(maxsize=64)
def _std_tensor(std: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """The fill's std on the device, made once per value (a captured step must not copy to the device)."""
    return torch.tensor([std], dtype=dtype, device=device)


def philox_words(block: int, counter: int, key: tuple[int, int]) -> tuple[int, int, int, int]:
    """The Philox4x32-10 output words of counter (block mod 2^32, block / 2^32, counter mod 2^32,
    counter / 2^32) under ``key``: the generator itself, for known-answer tests."""
    signed = [w - (1 << 64) if w >= 1 << 63 else w for w in (block, counter)]
    return tuple(torch.ops.tdlm.philox_words(signed[0], signed[1], key[0], key[1]))
