"""Blocks of MD steps replayed from one CUDA graph.

On a GPU an MD step at the paper's sizes (N = 10) is a few dozen small kernels whose launch
costs more than their work. `GraphedSteps` captures `steps` whole MD steps (forces and the
Langevin update, as a callable that runs n steps) once as a CUDA graph and then advances by
replaying it: one launch per block instead of one per kernel.

Safe by construction and by check:
- What is captured never depends on the host: the forces write into preallocated buffers and
  a capturable optimizer (`LangevinOptimizer(capturable=True)`, the CUDA default) is a fixed
  kernel sequence with no host sync. Its generator is registered with the graph, so every
  replay draws fresh noise from the same Philox stream and moves the generator on as the eager
  steps would (a checkpoint between blocks resumes the same trajectory).
- A graph is tied to the identity and layout of every tensor it touches (the caller's `key`);
  after a replica spawn, a checkpoint load or new hyper-parameters it is captured anew.
- Right after each capture one replay is compared bit for bit with the same steps taken
  eagerly from the same positions, velocities and generator state. On any difference, or a
  capture or that replay failing, a warning says why and the machine stays on eager steps.
  Either way the trajectory is the eager one.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

__all__ = ["CudaGraphBackend", "GraphBackend", "GraphedSteps", "StepProgram", "WARMUP_STEPS"]

WARMUP_STEPS = 2
"""Eager steps on the capture stream before each capture (lazy library set-up happens there)."""


class GraphBackend(Protocol):
    """How steps are warmed up and captured (CUDA here; an emulation in the tests)."""

    def warm_up(self, run: Callable[[], None]) -> None:
        """Run `run` eagerly where the capture will happen."""

    def capture(self, run: Callable[[], None], generator: torch.Generator) -> Callable[[], None]:
        """Record `run` without executing it; returns the replay."""


class CudaGraphBackend:
    """`torch.cuda.CUDAGraph` on a side stream, with the optimizer's generator registered."""

    def __init__(self) -> None:
        self._stream: torch.cuda.Stream | None = None

    def _side_stream(self) -> torch.cuda.Stream:
        if self._stream is None:
            self._stream = torch.cuda.Stream()
        return self._stream

    def warm_up(self, run: Callable[[], None]) -> None:
        stream = self._side_stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            run()
        torch.cuda.current_stream().wait_stream(stream)

    def capture(self, run: Callable[[], None], generator: torch.Generator) -> Callable[[], None]:
        if generator.device.type != "cuda":
            raise RuntimeError(f"CUDA graphs need a CUDA machine, the generator is on {generator.device}")
        graph = torch.cuda.CUDAGraph()
        graph.register_generator_state(generator)
        with torch.cuda.graph(graph, stream=self._side_stream()):
            run()
        return graph.replay


@dataclass
class StepProgram:
    """What a block of steps is made of, as the integrator hands it over.

    ``run(n)`` takes n MD steps from the current state with no host-side bookkeeping (so the
    same Python can be captured); ``tensors`` are what a step changes (positions and velocities);
    ``generator`` is the noise generator; ``key`` identifies the layout a captured graph is tied
    to (None: not capturable).
    """

    run: Callable[[int], None]
    tensors: list[Tensor]
    generator: torch.Generator
    key: Hashable | None


class GraphedSteps:
    """Advance `steps` MD steps at a time by replaying a checked CUDA graph of a `StepProgram`.

    `block(key)` says how many steps the next `advance` takes (`steps` when a graph for `key`
    is ready, `WARMUP_STEPS + steps` when it must first be captured and checked, 0 once it has
    been given up); the caller only asks for a block that fits before its next event, and does
    its own bookkeeping (step count, cached forces) after it.
    """

    def __init__(self, steps: int, backend: GraphBackend | None = None) -> None:
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be an integer >= 1, got {steps}")
        self.steps = int(steps)
        self.backend: GraphBackend = CudaGraphBackend() if backend is None else backend
        self.problem: str | None = None  # why the steps stay eager
        self.captures = 0  # captures made or tried
        self._key: Hashable | None = None
        self._replay: Callable[[], None] | None = None

    def block(self, key: Hashable | None) -> int:
        if key is None and self.problem is None:
            self._give_up("the optimizer's step is not capturable (LangevinOptimizer(capturable=True), the CUDA "
                          "default)")
        if self.problem is not None:
            return 0
        return self.steps if (self._replay is not None and key == self._key) else WARMUP_STEPS + self.steps

    def advance(self, program: StepProgram) -> None:
        """Take `block(program.key)` MD steps: one replay, or warm-up, capture, check and the checked steps."""
        if self._replay is not None and program.key == self._key:
            self._replay()
            return
        self._replay = self._key = None
        self.backend.warm_up(lambda: program.run(WARMUP_STEPS))
        replay = self._capture(program)
        if replay is None:
            program.run(self.steps)
        else:
            self._check(program, replay)  # takes the block's steps eagerly
        self.captures += 1

    def _give_up(self, why: str) -> None:
        self.problem = why
        warnings.warn(f"CUDA graph of {self.steps} MD steps not used, eager steps instead: {why}", stacklevel=3)

    def _capture(self, program: StepProgram) -> Callable[[], None] | None:
        try:
            return self.backend.capture(lambda: program.run(self.steps), program.generator)
        except Exception as error:  # noqa: BLE001 - any capture failure falls back to eager
            self._give_up(f"capture failed ({type(error).__name__}: {error})")
            return None

    def _check(self, program: StepProgram, replay: Callable[[], None]) -> None:
        """One replay against the same steps taken eagerly, bit for bit; the eager result is kept."""
        tensors = program.tensors
        try:
            start = [t.clone() for t in tensors]
        except torch.OutOfMemoryError as error:  # the check holds two copies of x and v for a moment
            self._give_up(f"no memory for the check against eager steps ({error})")
            program.run(self.steps)
            return
        generator_state = program.generator.get_state()
        try:
            replay()
            graphed = [t.clone() for t in tensors]
        except Exception as error:  # noqa: BLE001 - a failing replay falls back to eager
            self._give_up(f"replay failed ({type(error).__name__}: {error})")
            graphed = None
        for t, s in zip(tensors, start):
            t.copy_(s)
        program.generator.set_state(generator_state)
        program.run(self.steps)
        if graphed is None:
            return
        differing = [i for i, (g, t) in enumerate(zip(graphed, tensors)) if not torch.equal(g, t)]
        if differing:
            worst = max((graphed[i] - tensors[i]).abs().max().item() for i in differing)
            self._give_up(f"a replay differs from the eager steps in {len(differing)} of {len(tensors)} tensors "
                          f"(largest difference {worst:.3g})")
            return
        self._replay, self._key = replay, program.key
