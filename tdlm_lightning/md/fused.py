"""The compiled one-pass Langevin step and the philox noise stream: ``torch.ops.tdlm`` ops from
``kernels/csrc/langevin_step.cpp``, built with the other kernels by `tdlm_lightning.kernels.build`.

The eager step is a dozen torch kernels, each a full pass over the state through memory; the
compiled step does the same operations element by element in one pass, rounding as torch does,
so it gives the eager step's numbers bit for bit (tests/test_fused_step.py checks that).
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from tdlm_lightning.kernels import build

__all__ = ["DTYPES", "available", "langevin_step_", "philox_normal_", "philox_words", "problem"]

DTYPES = (torch.float32, torch.float64)
OPS = ("langevin_step_", "philox_normal_", "philox_words")


@lru_cache(maxsize=1)
def problem() -> str | None:
    """Why the compiled ops cannot run here (the build's error), or None when they can."""
    try:
        build.load()
    except build.KernelBuildError as error:
        return str(error)
    missing = [op for op in OPS if not hasattr(torch.ops.tdlm, op)]
    return f"the kernels built but lack torch.ops.tdlm.{missing[0]}" if missing else None


def available() -> bool:
    """Whether the compiled ops are built and loaded (building them the first time)."""
    return problem() is None


def langevin_step_(x: Tensor, v: Tensor, grad: Tensor, *, scheme: str, kick: float, drift: float,
                   damping: float, noise: Tensor | None = None, philox: tuple[int, int, int, int] | None = None,
                   noise_std: float = 0.0, bounds: tuple[float, float] | None = None) -> None:
    """x, v <- one step in place (flat contiguous CPU float32/64 tensors alike).

    kick = -dt/m, drift = the length of each drift (dt/2 for baoa, dt for paper), damping the
    thermostat's factor on v. The noise term is ``noise`` (already scaled), or values ``first``
    on of the philox stream's step ``counter`` times ``noise_std`` with ``philox`` = (key0, key1,
    counter, first), or none (damping only).
    """
    torch.ops.tdlm.langevin_step_(x, v, grad, scheme=scheme, kick=kick, drift=drift, damping=damping, noise=noise,
                                  philox=None if philox is None else list(philox), noise_std=noise_std,
                                  bounds=None if bounds is None else list(bounds))


def philox_normal_(out: Tensor, first: int, counter: int, key: tuple[int, int], std: float = 1.0) -> Tensor:
    """out (contiguous CPU float32/64) <- values first .. of the philox stream's step ``counter``, times std."""
    return torch.ops.tdlm.philox_normal_(out, first, counter, key[0], key[1], std)


def philox_words(block: int, counter: int, key: tuple[int, int]) -> tuple[int, int, int, int]:
    """The Philox4x32-10 output words of counter (block mod 2^32, block / 2^32, counter mod 2^32,
    counter / 2^32) under ``key``: the generator itself, for known-answer tests."""
    signed = [w - (1 << 64) if w >= 1 << 63 else w for w in (block, counter)]
    return tuple(torch.ops.tdlm.philox_words(signed[0], signed[1], key[0], key[1]))
