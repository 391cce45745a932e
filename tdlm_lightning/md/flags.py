"""What `LangevinOptimizer`'s implementation flags resolve to on a device: the noise stream, the
compiled step, capturable.

``fused`` and ``foreach`` choose how a step is computed, never what it computes: the noise
stream's default depends only on the device (``"philox"`` where the compiled philox ops run
there, else ``"torch"``), so switching either flag keeps the trajectory. ``capturable`` (default:
on CUDA) asks for steps without host reads; where the philox counter is a host integer (the
compiled CPU kernels) that excludes the philox stream and the compiled step, so there a
capturable step defaults to the torch stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tdlm_lightning.md import fused as fused_op
from tdlm_lightning.md.noise import STREAMS

__all__ = ["Flags", "Resolved"]


@dataclass(frozen=True)
class Resolved:
    """What the flags came to on a device."""

    stream: str
    fused: bool
    capturable: bool


def _flag(value: object, name: str) -> None:
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"{name} must be None, True or False, got {value!r}")


def counter_on_device(device: torch.device) -> bool:
    """Whether the philox counter lives on the device there (`md.noise.NoiseSource.restore`), so
    that a capturable step can take the philox stream and the compiled step."""
    return fused_op.implementation(device) == "triton"


@dataclass(frozen=True)
class Flags:
    """The flags as asked (None: the default); `resolve` turns them into a `Resolved`."""

    noise: str | None = None
    foreach: bool | None = None
    fused: bool | None = None
    capturable: bool | None = None

    def __post_init__(self) -> None:
        for name in ("foreach", "fused", "capturable"):
            _flag(getattr(self, name), name)
        if self.noise is not None and self.noise not in STREAMS:
            raise ValueError(f"noise must be None or one of {STREAMS}, got {self.noise!r}")
        if self.fused and self.foreach:
            raise ValueError("fused=True and foreach=True exclude each other")

    def resolve(self, device: torch.device) -> Resolved:
        """The stream, the compiled step and capturable on ``device``; a ValueError naming the flag
        where the flags cannot be had together there."""
        compiled = fused_op.problem(device)  # None where the compiled step and philox ops run
        capturable = self.capturable if self.capturable is not None else device.type == "cuda"
        host_counter = capturable and not counter_on_device(device)
        stream = self.noise or ("torch" if host_counter or compiled is not None else "philox")
        if host_counter and (self.fused or stream == "philox"):
            what = "fused=True" if self.fused else "noise='philox'"
            raise ValueError(f"capturable=True excludes {what} on {device.type}: the philox counter and the "
                             "compiled step take host integers there, which a CUDA graph would freeze")
        if self.fused and compiled is not None:
            raise ValueError(f"fused=True, but the compiled step cannot run: {compiled}")
        fused = self.fused if self.fused is not None else not (self.foreach or host_counter or compiled is not None)
        return Resolved(stream, fused, capturable)
