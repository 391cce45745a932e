"""Memory traffic of one MD step on the GPU code path, and what it implies for a GPU (a model, not a timing).

    python benchmarks/step_traffic.py [--M 2000 --N 10 --L 10 --replicas 160] [--bandwidth 3.0e12]

Runs one MD step of the capturable path (`LangevinOptimizer(capturable=True)`, the CUDA
default: the torch backend, the branch-free fold) on CPU under a dispatch mode that counts,
for every aten op, the bytes of its tensor arguments and results: a lower bound on the memory
traffic the same kernels cause on a GPU (each tensor read or written once per kernel; caches
ignored, which at the paper's shape, 121 MB of state for 160 replicas against an H100's 50 MB
of L2, is close). Prints the kernels and bytes per step, the bytes in units of the state, and
the bandwidth-bound floor of a step's time at `--bandwidth` bytes/s (default 3.0e12: what a
device-to-device copy reached on this project's H100 machines, read and write counted) with the
Fig. 3 run's 5e7 steps, next to the floor of an ideal step that reads and writes positions and
velocities once.
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

import bench

PAPER_STEPS = 50_000_000


def _tensors(value: object) -> list[torch.Tensor]:
    return [t for t in tree_leaves(value) if isinstance(t, torch.Tensor)]


class TrafficCounter(TorchDispatchMode):
    """Bytes of every tensor argument and result of each non-view aten op, per op name."""

    def __init__(self) -> None:
        super().__init__()
        self.bytes: Counter[str] = Counter()
        self.kernels: Counter[str] = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if not any(r.alias_info is not None and not r.alias_info.is_write for r in func._schema.returns):
            touched = {id(t): t for t in _tensors(list(args) + list(kwargs.values())) + _tensors(out)}
            name = func.overloadpacket.__name__
            self.bytes[name] += sum(t.numel() * t.element_size() for t in touched.values())
            self.kernels[name] += 1
        return out


def main(argv: list[str] | None = None) -> tuple[int, int, int]:
    """Print the report; returns (kernels, bytes the update moves, bytes of state) per MD step."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for key, default in (("M", 2000), ("N", 10), ("L", 10), ("replicas", 160)):
        parser.add_argument(f"--{key}", type=int, default=default)
    parser.add_argument("--bandwidth", type=float, default=3.0e12, help="GPU memory bandwidth, bytes/s")
    args = parser.parse_args(argv)
    shape = bench.parse_args(f"--M {args.M} --N {args.N} --L {args.L} --replicas {args.replicas} --device cpu "
                             "--backend torch".split())  # the kernels a GPU runs
    forces, update = TrafficCounter(), TrafficCounter()
    machine = bench.make_machine(shape)
    optimizer = machine.make_optimizer(capturable=True)
    machine.integrate(2, optimizer)
    machine.invalidate_forces()
    with forces:
        machine.forces()
    with update:
        optimizer.step()
    state_bytes = sum(t.numel() * t.element_size() for t in machine.state)
    total = sum(forces.bytes.values()) + sum(update.bytes.values())
    kernels = sum(forces.kernels.values()) + sum(update.kernels.values())
    floor, ideal = total / args.bandwidth, 4 * state_bytes / args.bandwidth
    print(f"M={args.M} N={args.N} L={args.L} replicas={args.replicas}: state {state_bytes / 1e6:.1f} MB")
    print(f"one MD step: {kernels} kernels, {total / 1e6:.0f} MB moved = {total / state_bytes:.1f} x the state")
    for part, counter in (("forces", forces), ("update", update)):
        moved = sum(counter.bytes.values())
        print(f"  {part}: {sum(counter.kernels.values())} kernels, {moved / state_bytes:.1f} x the state; most: "
              + ", ".join(f"{name} {n / state_bytes:.1f}x" for name, n in counter.bytes.most_common(4)))
    print(f"bandwidth floor at {args.bandwidth / 1e12:.1f} TB/s: {floor * 1e6:.0f} us/step, "
          f"{PAPER_STEPS * floor / 3600:.1f} h for 5e7 steps (an ideal step moving x and v in and out once: "
          f"{ideal * 1e6:.0f} us/step, {PAPER_STEPS * ideal / 3600:.1f} h)")
    return kernels, sum(update.bytes.values()), state_bytes


if __name__ == "__main__":
    main()
