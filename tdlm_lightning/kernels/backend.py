"""Which implementation runs the forces and the Langevin update: the ``machine.backend`` key.

* ``torch``: torch operators only, on any device;
* ``native``: the compiled CPU kernels of this package (`kernels.build`), an error where they
  cannot be built;
* ``auto``: ``native`` on a CPU where the kernels build, else ``torch``, and it says why.
The choice and its reason are recorded in every run's ``run.json`` and checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tdlm_lightning.kernels import build

__all__ = ["BACKENDS", "Backend", "resolve"]

BACKENDS = ("auto", "torch", "native")


@dataclass(frozen=True)
class Backend:
    """A resolved backend: ``name`` is ``torch`` or ``native``; ``reason`` says why it was picked."""

    name: str
    reason: str

    @property
    def native(self) -> bool:
        return self.name == "native"


def resolve(requested: str, device: torch.device | str) -> Backend:
    """The backend that runs for ``requested`` on ``device``; builds the native kernels if needed."""
    device = torch.device(device)
    if requested not in BACKENDS:
        raise ValueError(f"machine.backend must be one of {BACKENDS}, got {requested!r}")
    if requested == "torch":
        return Backend("torch", "requested")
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
