"""A CPU stand-in for CUDA graph capture, to test `GraphedSteps` and the capturable step without a GPU.

`EmulatedGraphBackend.capture` runs the function once under a dispatch mode that records every
aten op with its (tensor) arguments, then undoes every write it made and rewinds the generator,
as a real capture executes nothing. The replay re-executes the recorded ops on the same tensor
objects (static addresses, out-of-place results copied into the recorded outputs), so, as with
a CUDA graph, Python runs only at capture: anything a step decides in Python, or reads back
from a tensor, is frozen then. Reading a tensor's value during capture (`.item()`, `equal`,
`nonzero`: a host sync, which a CUDA capture refuses) raises here too.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

aten = torch.ops.aten
HOST_READS = {aten._local_scalar_dense.default, aten.equal.default, aten.is_nonzero.default,
              aten.nonzero.default}


class HostSyncDuringCapture(RuntimeError):
    """A tensor's value was read on the host while capturing."""


def _tensors(value: object) -> list[torch.Tensor]:
    return [t for t in tree_leaves(value) if isinstance(t, torch.Tensor)]


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.ops: list[tuple] = []  # (func, args, kwargs, recorded outputs)
        self.undo: list[tuple[torch.Tensor, torch.Tensor]] = []  # (written tensor, its value before)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in HOST_READS:
            raise HostSyncDuringCapture(f"{func} reads a tensor on the host during capture")
        schema = func._schema
        values = list(args) + [kwargs.get(a.name) for a in schema.arguments[len(args):]]
        for argument, value in zip(schema.arguments, values):
            if argument.alias_info is not None and argument.alias_info.is_write:
                self.undo += [(t, t.clone()) for t in _tensors(value)]
        out = func(*args, **kwargs)
        is_view = any(r.alias_info is not None and not r.alias_info.is_write for r in schema.returns)
        if not is_view:
            self.ops.append((func, args, kwargs, out))
        return out

    @torch.no_grad()
    def replay(self) -> None:
        for func, args, kwargs, recorded in self.ops:
            result = func(*args, **kwargs)
            for static, fresh in zip(_tensors(recorded), _tensors(result)):
                if fresh.data_ptr() != static.data_ptr():
                    static.copy_(fresh)

    @torch.no_grad()
    def rewind(self) -> None:
        for tensor, before in reversed(self.undo):
            tensor.copy_(before)
        self.undo.clear()


class EmulatedGraphBackend:
    """`GraphBackend` for CPU tests: record once, undo, replay the recorded ops."""

    def __init__(self) -> None:
        self.replays = 0

    def warm_up(self, run: Callable[[], None]) -> None:
        run()

    def capture(self, run: Callable[[], None], generator: torch.Generator) -> Callable[[], None]:
        state = generator.get_state()
        recorder = _Recorder()
        try:
            with recorder:
                run()
        finally:
            recorder.rewind()
            generator.set_state(state)

        def replay() -> None:
            self.replays += 1
            recorder.replay()

        return replay
