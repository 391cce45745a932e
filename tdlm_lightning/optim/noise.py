"""The Gaussian noise of a Langevin step: one generator, one draw per dtype, optionally drawn ahead.

On CPU, `normal_` (mt19937 + Box-Muller) costs ~3-4 ns per number, a fifth to a third of an MD
step at the benchmark's size. The next step's noise does not depend on the state, so a
`NoiseSource` with prefetch draws it on a worker thread (another core; torch releases the GIL)
while the caller computes forces. The stream is unchanged by this: draws happen in the same
order on the same generator, and whenever anything else needs the generator (its state for a
checkpoint, a velocity draw, a draw of other shapes) a draw in flight is waited for and rolled
back, so the generator is exactly where it would be without prefetch.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import torch
from torch import Tensor

__all__ = ["NoisePlan", "NoiseSource", "plan_of"]

NoisePlan = tuple[tuple[torch.dtype, tuple[tuple[int, float], ...]], ...]
"""What one step draws: per dtype, in drawing order, its segments (number of values, std)."""

PREFETCH_MIN_NUMEL = 1 << 18
"""Below this many numbers a draw (< ~1 ms) is not worth a thread hand-off (~0.1 ms)."""


class NoiseSource:
    """Gaussian noise from one generator into preallocated flat buffers (one per dtype).

    Each buffer is drawn in one `normal_` call and holds its segments one after another, each
    scaled by its std (inside the draw when the dtype's segments share one std), so that the
    caller adds it without another pass.

    ``prefetch=True`` draws the next step's noise (same plan) on a worker thread as soon as the
    caller says the current buffers are consumed (`consumed`); only plans of at least
    `PREFETCH_MIN_NUMEL` numbers are prefetched.
    """

    def __init__(self, generator: torch.Generator, device: torch.device, prefetch: bool) -> None:
        self._generator = generator
        self._device = device
        self.prefetch = prefetch
        self._buffers: dict[torch.dtype, Tensor] = {}
        self._executor: ThreadPoolExecutor | None = None
        self._pending: tuple[NoisePlan, Tensor, Future] | None = None  # plan, state before, draw

    @property
    def generator(self) -> torch.Generator:
        """The generator, at the state it would have with no draw in flight."""
        self.settle()
        return self._generator

    def get_state(self) -> Tensor:
        """The generator state without any draw in flight (for a checkpoint)."""
        if self._pending is not None:
            return self._pending[1].clone()
        return self._generator.get_state()

    def set_state(self, state: Tensor) -> None:
        """Discard any draw in flight and restore the generator."""
        self._wait()
        self._generator.set_state(state)

    def _wait(self) -> tuple[NoisePlan, Tensor] | None:
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        pending[2].result()  # re-raises what failed on the worker
        return pending[0], pending[1]

    def settle(self) -> None:
        """Undo a draw in flight: wait for it and put the generator back to before it."""
        waited = self._wait()
        if waited is not None:
            self._generator.set_state(waited[1])

    def _buffer(self, dtype: torch.dtype, numel: int) -> Tensor:
        buf = self._buffers.get(dtype)
        if buf is None or buf.numel() != numel:
            buf = self._buffers[dtype] = torch.empty(numel, dtype=dtype, device=self._device)
        return buf

    def _fill(self, plan: NoisePlan) -> None:
        for dtype, segments in plan:
            buf = self._buffers[dtype]
            stds = {std for _, std in segments}
            if len(stds) == 1:
                buf.normal_(0.0, stds.pop(), generator=self._generator)
                continue
            buf.normal_(generator=self._generator)
            for chunk, (_, std) in zip(buf.split([numel for numel, _ in segments]), segments):
                chunk.mul_(std)

    def draw(self, plan: NoisePlan) -> dict[torch.dtype, Tensor]:
        """Fresh noise for `plan`, one flat buffer per dtype (valid until `consumed`)."""
        waited = self._wait()
        if waited is not None and waited[0] != plan:
            self._generator.set_state(waited[1])  # drawn for other shapes: roll back, draw anew
            waited = None
        buffers = {dtype: self._buffer(dtype, sum(n for n, _ in segments)) for dtype, segments in plan}
        if waited is None:
            self._fill(plan)
        return buffers

    def consumed(self, plan: NoisePlan) -> None:
        """The buffers of `plan` are no longer needed: start drawing the next ones if prefetching."""
        if not self.prefetch or sum(n for _, segments in plan for n, _ in segments) < PREFETCH_MIN_NUMEL:
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="langevin-noise")
        before = self._generator.get_state()
        self._pending = (plan, before, self._executor.submit(self._fill, plan))

    def buffers(self) -> list[Tensor]:
        """The preallocated noise buffers (what this source keeps alive)."""
        return list(self._buffers.values())


def plan_of(segments: list[tuple[torch.dtype, int, float]]) -> NoisePlan:
    """The plan that draws (dtype, number of values, std) segments, grouped by dtype in order."""
    by_dtype: dict[torch.dtype, list[tuple[int, float]]] = {}
    for dtype, numel, std in segments:
        by_dtype.setdefault(dtype, []).append((numel, std))
    return tuple((dtype, tuple(entries)) for dtype, entries in by_dtype.items())
