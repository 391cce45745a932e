"""Bytes and FLOPs of every aten op that a piece of torch code runs, counted under a dispatch mode.

`TrafficCounter` records one `OpCount` per op that is not a view or an allocation (on a GPU,
one kernel each): every tensor argument read once, every one the op mutates written (``out=``
arguments and `WRITE_ONLY` ops' first argument only written), every fresh result written; a
matrix product's multiply-adds (m n k), one operation per written element otherwise.
`step_ops` counts one MD step of the eager GPU path (``machine.backend=torch``) this way, on any
device, with the walls folded in the GPU's passes (`walls.DEVICE_CHUNK`) also on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from unittest import mock

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

import bench
from tdlm_lightning.md import walls

PRODUCTS = {"mm": 0, "bmm": 0, "addmm": 1, "baddbmm": 1, "addbmm": 1}
"""Matrix products by name, and the position of their first matrix (its last dim is k)."""
NO_KERNEL = ("empty", "new_empty", "_record_function")
"""Name prefixes of ops that move no data: allocations, profiler marks."""
WRITE_ONLY = {"copy_", "fill_", "zero_", "normal_", "uniform_"}
"""In-place ops that write their first argument without reading it."""


@dataclass(frozen=True)
class OpCount:
    """One op's bytes read and written, and its work: multiply-adds of a product, else operations."""

    name: str
    read: int
    written: int
    fma: int = 0
    ops: int = 0


def _tensors(value: object) -> dict[int, torch.Tensor]:
    return {id(t): t for t in tree_leaves(value) if isinstance(t, torch.Tensor)}


def _nbytes(tensors: dict[int, torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors.values())


class TrafficCounter(TorchDispatchMode):
    """The `OpCount` of every op run inside it, in order (``ops``)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: list[OpCount] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        name = func.overloadpacket.__name__
        returns = func._schema.returns
        if name.startswith(NO_KERNEL) or any(r.alias_info is not None and not r.alias_info.is_write for r in returns):
            return out
        values = dict(zip((a.name for a in func._schema.arguments), args)) | kwargs
        read, written = {}, {}
        for argument in func._schema.arguments:
            tensors = _tensors(values.get(argument.name))
            mutated = argument.alias_info is not None and argument.alias_info.is_write
            if mutated:
                written |= tensors
            if not mutated or not (argument.kwarg_only or name in WRITE_ONLY):
                read |= tensors
        for r, value in zip(returns, out if isinstance(out, (tuple, list)) else (out,)):
            if r.alias_info is None:
                written |= _tensors(value)
        elements = sum(t.numel() for t in written.values())
        work = {"fma": elements * args[PRODUCTS[name]].shape[-1]} if name in PRODUCTS else {"ops": elements}
        self.ops.append(OpCount(name, _nbytes(read), _nbytes(written), **work))
        return out


def step_ops(machine: bench.Simulation) -> list[OpCount]:
    """The ops of one MD step of the eager GPU path (forces, then a capturable update)."""
    optimizer = machine.make_optimizer(capturable=True)
    machine.advance(2)
    machine.invalidate_forces()
    counter = TrafficCounter()
    with mock.patch.object(walls, "CPU_CHUNK", walls.DEVICE_CHUNK), counter:
        machine.forces()
        optimizer.step()
    return counter.ops


def eager_machine(replicas: int, N: int, M: int, L: int) -> bench.Simulation:
    """A CPU machine of the torch backend at a shape, on the benchmark's MNIST images."""
    return bench.make_simulation(bench.parse_args(f"--M {M} --N {N} --L {L} --replicas {replicas} --device cpu "
                                               "--backend torch".split()))
