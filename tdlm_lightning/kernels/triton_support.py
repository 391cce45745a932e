"""Where the Triton kernels (`triton_step`, `triton_forces`) can run, and their import on demand.

Triton ships with the CUDA torch wheels but not with every wheel (macOS, some ARM builds), so
the package never imports it at import time. The kernels run on a CUDA device, and on CPU
tensors under Triton's interpreter (``TRITON_INTERPRET=1``, set before the first import of the
kernels), which is how the tests run them without a GPU.
"""

from __future__ import annotations

import importlib
import os
from functools import lru_cache
from types import ModuleType

import torch

__all__ = ["interpreted", "kernels", "kernels_forces", "problem"]


def interpreted() -> bool:
    """Whether Triton kernels run in its interpreter, on CPU tensors."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@lru_cache(maxsize=1)
def _import_problem() -> str | None:
    try:
        importlib.import_module("tdlm_lightning.kernels.triton_step")
        importlib.import_module("tdlm_lightning.kernels.triton_forces")
    except ImportError as error:
        return f"triton is not importable here ({error})"
    return None


def problem(device: torch.device | str) -> str | None:
    """Why the Triton kernels cannot run on ``device``, or None when they can."""
    device = torch.device(device)
    if device.type == "cpu" and not interpreted():
        return "the Triton kernels need a CUDA device (or TRITON_INTERPRET=1 to interpret them on CPU)"
    if device.type not in ("cpu", "cuda"):
        return f"the Triton kernels run on CUDA devices, not on {device.type}"
    if device.type == "cuda" and not torch.cuda.is_available():
        return "no CUDA device is available"
    return _import_problem()


def kernels() -> ModuleType:
    """The `triton_step` module (its ops registered as ``torch.ops.tdlm_triton``); check `problem` first."""
    return importlib.import_module("tdlm_lightning.kernels.triton_step")


def kernels_forces() -> ModuleType:
    """The `triton_forces` module (its ops registered as ``torch.ops.tdlm_triton``); check `problem` first."""
    return importlib.import_module("tdlm_lightning.kernels.triton_forces")
