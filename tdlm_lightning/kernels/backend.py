"""Which implementation runs the forces and the Langevin update: the ``machine.backend`` key.

* ``torch``: torch operators only, on any device;
* ``native``: the compiled CPU kernels of this package (`kernels.build`), an error where they
  cannot be built;
* ``triton``: the Triton kernels (`kernels.triton_step`) on a CUDA device, an error where
  triton or the device is missing; on CPU tensors only under ``TRITON_INTERPRET=1`` (tests);
* ``auto``: ``native`` on a CPU where the kernels build, ``triton`` on CUDA where triton imports,
  else ``torch``, and it says why.
The choice and its reason are recorded in every run's ``run.json`` and checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tdlm_lightning.kernels import build, triton_support

__all__ = ["BACKENDS", "Backend", "resolve"]

BACKENDS = ("auto", "torch", "native", "triton")


@dataclass(frozen=True)
class Backend:
    """A resolved backend: ``name`` is ``torch``, ``native`` or ``triton``; ``reason`` says why it was picked."""

    name: str
    reason: str

    @property
    def native(self) -> bool:
        return self.name == "native"

    @property
    def fused(self) -> bool:
        """Whether the Langevin update is the compiled one-pass step (native or triton)."""
        return self.name in ("native", "triton")


def resolve(requested: str, device: torch.device | str) -> Backend:
    """The backend that runs for ``requested`` on ``device``; builds the native kernels if needed."""
    device = torch.device(device)
    if requested not in BACKENDS:
        raise ValueError(f"machine.backend must be one of {BACKENDS}, got {requested!r}")
    if requested == "torch":
        return Backend("torch", "requested")
    if requested == "triton" or (requested == "auto" and device.type == "cuda"):
        return _triton(requested, device)
    if device.type != "cpu":
        if requested == "native":
            raise ValueError(f"machine.backend=native runs on CPU only, and this machine is on {device.type}")
        return Backend("torch", f"auto: the native kernels are CPU code and this machine is on {device.type}")
    try:
        build.load()
    except build.KernelBuildError as error:
        if requested == "native":
            raise build.KernelBuildError(f"machine.backend=native: {error}") from error
        return Backend("torch", f"auto: {error}")
    origin = "requested" if requested == "native" else "auto: the compiled kernels built for this CPU"
    return Backend("native", f"{origin} ({build.cpu_description()})")


def _triton(requested: str, device: torch.device) -> Backend:
    """``triton`` where its kernels run on ``device``; under ``auto`` on CUDA, ``torch`` where they do not."""
    problem = triton_support.problem(device)
    if problem is not None:
        if requested == "triton":
            raise ValueError(f"machine.backend=triton: {problem}")
        return Backend("torch", f"auto: {problem}")
    where = "the interpreter (TRITON_INTERPRET=1)" if device.type == "cpu" else torch.cuda.get_device_name(device)
    origin = "requested" if requested == "triton" else "auto: the Triton kernels run on this GPU"
    return Backend("triton", f"{origin} ({where})")
