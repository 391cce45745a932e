"""The Gaussian noise of a Langevin step: one stream, one draw per dtype, optionally drawn ahead.

Two streams. ``"philox"`` (`tdlm_lightning.optim.philox`, the CPU default): value e of step c is
a pure function of (key, c, e), made by a compiled fill (or its torch twin, with the same bits),
~2x faster than torch's ``normal_``; the state is the key and the step counter. ``"torch"``:
``normal_`` on the generator (mt19937 on CPU, Philox on CUDA, where a CUDA graph can capture and
replay it); the state is the generator's.

The next step's noise does not depend on the state, so a `NoiseSource` with prefetch draws it on
a worker thread (another core; torch and ctypes release the GIL) while the caller computes
forces. The stream is unchanged by this: for ``"philox"`` the draw ahead is of the next counter,
and is dropped if anything else is asked for; for ``"torch"`` draws happen in the same order on
the same generator, and whenever anything else needs the generator (its state for a checkpoint,
a velocity draw, a draw of other shapes) a draw in flight is waited for and rolled back, so the
generator is exactly where it would be without prefetch.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import torch
from torch import Tensor

from tdlm_lightning.optim import philox

__all__ = ["STREAMS", "NoisePlan", "NoiseSource", "plan_of"]

STREAMS = ("philox", "torch")

NoisePlan = tuple[tuple[torch.dtype, tuple[tuple[int, float], ...]], ...]
"""What one step draws: per dtype, in drawing order, its segments (number of values, std)."""

PREFETCH_MIN_NUMEL = 1 << 18
"""Below this many numbers a draw (< ~1 ms) is not worth a thread hand-off (~0.1 ms)."""


class NoiseSource:
    """Gaussian noise from one stream into preallocated flat buffers (one per dtype).

    Each buffer holds its segments one after another, each scaled by its std (inside the draw),
    so that the caller adds it without another pass. ``"philox"`` numbers the values of a step
    across the plan's buffers in order; ``"torch"`` draws each buffer in one `normal_` call.

    ``prefetch=True`` draws the next step's noise (same plan) on a worker thread as soon as the
    caller says the current buffers are consumed (`consumed`); only plans of at least
    `PREFETCH_MIN_NUMEL` numbers are prefetched.
    """

    def __init__(self, generator: torch.Generator, device: torch.device, prefetch: bool, stream: str = "torch") -> None:
        self._generator = generator
        self._device = device
        self.prefetch = prefetch
        self._buffers: dict[torch.dtype, Tensor] = {}
        self._executor: ThreadPoolExecutor | None = None
        # plan, what identifies the draw (the counter, or the generator state before it), the draw
        self._pending: tuple[NoisePlan, int | Tensor, Future] | None = None
        self._key: philox.PhiloxKey | None = philox.key_from(generator) if stream == "philox" else None
        self._counter = 0  # philox: the step whose noise `draw` gives next

    @property
    def stream(self) -> str:
        """"philox" (a key is set) or "torch"."""
        return "torch" if self._key is None else "philox"

    @property
    def generator(self) -> torch.Generator:
        """The generator, at the state it would have with no draw in flight (a philox draw ahead
        does not touch it, and is kept)."""
        if self.stream == "torch":
            self.settle()
        return self._generator

    def get_state(self) -> Tensor:
        """The generator state without any draw in flight (for a checkpoint)."""
        if self._pending is not None and self.stream == "torch":
            return self._pending[1].clone()
        return self._generator.get_state()

    def set_state(self, state: Tensor) -> None:
        """Discard any draw in flight and restore the generator."""
        self._wait()
        self._generator.set_state(state)

    def stream_state(self) -> dict | None:
        """The philox stream's key and counter (None for the torch stream, whose state is the generator's)."""
        return None if self._key is None else {"kind": "philox", "key": list(self._key), "counter": self._counter}

    def set_stream(self, state: dict | None) -> None:
        """Continue the stream `stream_state` described (None: the torch stream)."""
        self._wait()
        if state is None:
            self._key, self._counter = None, 0
            return
        if state.get("kind") != "philox" or len(state.get("key", ())) != 2:
            raise ValueError(f"not a noise stream state: {state!r}")
        self._key, self._counter = (int(state["key"][0]), int(state["key"][1])), int(state["counter"])

    def _wait(self) -> tuple[NoisePlan, int | Tensor] | None:
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        pending[2].result()  # re-raises what failed on the worker
        return pending[0], pending[1]

    def settle(self) -> None:
        """Undo a draw in flight: wait for it and, for the torch stream, put the generator back to before it."""
        waited = self._wait()
        if waited is not None and self.stream == "torch":
            self._generator.set_state(waited[1])

    def _buffer(self, dtype: torch.dtype, numel: int) -> Tensor:
        buf = self._buffers.get(dtype)
        if buf is None or buf.numel() != numel:
            buf = self._buffers[dtype] = torch.empty(numel, dtype=dtype, device=self._device)
        return buf

    def _fill(self, plan: NoisePlan, counter: int) -> None:
        first = 0
        for dtype, segments in plan:
            buf = self._buffers[dtype]
            chunks = buf.split([numel for numel, _ in segments])
            if self.stream == "philox":
                for chunk, (numel, std) in zip(chunks, segments):
                    philox.fill_(chunk, first, counter, self._key, std)
                    first += numel
                continue
            stds = {std for _, std in segments}
            if len(stds) == 1:
                buf.normal_(0.0, stds.pop(), generator=self._generator)
                continue
            buf.normal_(generator=self._generator)
            for chunk, (_, std) in zip(chunks, segments):
                chunk.mul_(std)

    def draw(self, plan: NoisePlan) -> dict[torch.dtype, Tensor]:
        """Fresh noise for `plan`, one flat buffer per dtype (valid until `consumed`)."""
        waited = self._wait()
        if waited is not None and waited[0] != plan:
            if self.stream == "torch":
                self._generator.set_state(waited[1])  # drawn for other shapes: roll back, draw anew
            waited = None
        buffers = {dtype: self._buffer(dtype, sum(n for n, _ in segments)) for dtype, segments in plan}
        if waited is None:
            self._fill(plan, self._counter)
        return buffers

    @property
    def counter(self) -> int:
        """The philox step whose noise comes next (what a kernel making the noise itself needs)."""
        return self._counter

    @property
    def key(self) -> philox.PhiloxKey | None:
        """The philox key (None for the torch stream)."""
        return self._key

    def prefetches(self, plan: NoisePlan) -> bool:
        """Whether `consumed` starts drawing the next noise of ``plan`` ahead on the worker."""
        return self.prefetches_numel(sum(n for _, segments in plan for n, _ in segments))

    def prefetches_numel(self, numel: int) -> bool:
        """Whether a step that draws ``numel`` numbers has the next step's drawn ahead."""
        return self.prefetch and numel >= PREFETCH_MIN_NUMEL

    def consumed(self, plan: NoisePlan) -> None:
        """The noise of `plan` for this step is used (its buffers are free): the stream moves on,
        and the next draw starts if prefetching."""
        self._counter += 1
        if not self.prefetches(plan):
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="langevin-noise")
        before = self._counter if self.stream == "philox" else self._generator.get_state()
        self._pending = (plan, before, self._executor.submit(self._fill, plan, self._counter))

    def buffers(self) -> list[Tensor]:
        """The preallocated noise buffers (what this source keeps alive)."""
        return list(self._buffers.values())


def plan_of(segments: list[tuple[torch.dtype, int, float]]) -> NoisePlan:
    """The plan that draws (dtype, number of values, std) segments, grouped by dtype in order."""
    by_dtype: dict[torch.dtype, list[tuple[int, float]]] = {}
    for dtype, numel, std in segments:
        by_dtype.setdefault(dtype, []).append((numel, std))
    return tuple((dtype, tuple(entries)) for dtype, entries in by_dtype.items())
