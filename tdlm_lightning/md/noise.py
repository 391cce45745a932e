"""The Gaussian noise of the thermostat: one stream per optimizer, exactly resumable.

Two streams. ``"torch"``: ``normal_`` on the optimizer's generator (mt19937 on CPU, Philox on
CUDA, where a CUDA graph can capture and replay it), one draw per dtype per step into
preallocated buffers; its state is the generator's. ``"philox"`` (`tdlm_lightning.md.philox`):
counter-based, made inside the compiled step (or by the compiled fill for an eager step); its
state is a key and the step counter. Either way the values of a step depend only on the state,
never on how the update is computed, so the fused, foreach and per-tensor steps agree.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from tdlm_lightning.md.fused import implementation
from tdlm_lightning.md.philox import PhiloxNoise, PhiloxStream, key_from

__all__ = ["STREAMS", "NoiseSource", "Segment"]

STREAMS = ("philox", "torch")

Segment = tuple[torch.dtype, torch.Size, float]
"""A tensor's share of a step's noise: (dtype, shape, std)."""


class NoiseSource:
    """The noise of each step, from the ``"torch"`` or the ``"philox"`` stream (see the module)."""

    def __init__(self, generator: torch.Generator, stream: str) -> None:
        if stream not in STREAMS:
            raise ValueError(f"noise must be one of {STREAMS}, got {stream!r}")
        self.generator = generator
        self.philox: PhiloxStream | None = None
        if stream == "philox":
            self.restore(PhiloxStream(key_from(generator)))
        self._buffers: dict[torch.dtype, Tensor] = {}
        self._views: tuple[tuple[Segment, ...], list[Tensor]] | None = None

    @property
    def stream(self) -> str:
        """"philox" or "torch"."""
        return "torch" if self.philox is None else "philox"

    def draw(self, segments: tuple[Segment, ...]) -> list[Tensor]:
        """Fresh torch-stream noise, one view per segment (each times its std), drawn with one
        ``normal_`` per dtype into flat buffers that are kept from step to step."""
        views = self._bind(segments)
        for dtype, buffer in self._buffers.items():
            stds = {std for d, _, std in segments if d == dtype}
            if len(stds) == 1:
                buffer.normal_(0.0, stds.pop(), generator=self.generator)
                continue
            buffer.normal_(generator=self.generator)
            for (d, _, std), view in zip(segments, views):
                if d == dtype:
                    view.mul_(std)
        return views

    def _bind(self, segments: tuple[Segment, ...]) -> list[Tensor]:
        """The views of `draw`: per dtype, the segments of that dtype one after another in a buffer."""
        if self._views is not None and self._views[0] == segments:
            return self._views[1]
        sizes: dict[torch.dtype, int] = {}
        for dtype, shape, _ in segments:
            sizes[dtype] = sizes.get(dtype, 0) + shape.numel()
        device = self.generator.device
        self._buffers = {dtype: torch.empty(n, dtype=dtype, device=device) for dtype, n in sizes.items()}
        taken = dict.fromkeys(sizes, 0)
        views = []
        for dtype, shape, _ in segments:
            start, taken[dtype] = taken[dtype], taken[dtype] + shape.numel()
            views.append(self._buffers[dtype][start : taken[dtype]].view(shape))
        self._views = (segments, views)
        return views

    def restore(self, philox: PhiloxStream | None) -> None:
        """Continue ``philox`` (None: the torch stream); where the Triton kernels make the noise its
        counter lives on the generator's device, so that a CUDA graph can capture the steps."""
        if philox is not None and implementation(self.generator.device) == "triton":
            philox.on_device(self.generator.device)
        self.philox = philox

    def philox_step(self, firsts: tuple[int, ...]) -> PhiloxNoise:
        """This step's philox noise for tensors starting at ``firsts`` in the step's stream."""
        assert self.philox is not None
        return self.philox.noise(firsts)

    def advance(self) -> None:
        """The step's philox noise is used: the stream moves on to the next counter."""
        assert self.philox is not None
        self.philox.advance()

    def stream_state(self) -> dict[str, Any] | None:
        """The philox stream's state (None for the torch stream, whose state is the generator's)."""
        return None if self.philox is None else self.philox.state()

    def buffers(self) -> list[Tensor]:
        """The torch stream's buffers and the philox stream's device state (their addresses must
        stay put for a captured CUDA graph)."""
        return list(self._buffers.values()) + self.device_state()

    def device_state(self) -> list[Tensor]:
        """What a step changes of the stream on the device: the philox counter where it lives there."""
        return [] if self.philox is None or self.philox.words is None else [self.philox.words]
