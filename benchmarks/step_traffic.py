"""Memory traffic of one MD step on the GPU code paths, and what it implies for a GPU (a model, not a timing).

    python benchmarks/step_traffic.py [--M 2000 --N 10 --L 10 --replicas 160] [--bandwidth 3.0e12]

Counts, on CPU, the bytes one MD step moves on two GPU paths:

* the eager path (`LangevinOptimizer(capturable=True)`, the torch backend: the foreach update
  and the branch-free fold), run under a dispatch mode that counts, for every aten op, the bytes
  of its tensor arguments and results;
* the fused path (``machine.backend=triton``): `TritonForces` (the first layer's GEMMs and two
  fused passes over the spins) and the update as one call of
  ``torch.ops.tdlm_triton.langevin_step_`` on the packed state. Its Triton ops are counted from
  their schema (every tensor argument read once, every argument they mutate written once, or
  only written where `WRITE_ONLY` says so) without running them, since a Triton kernel needs a
  GPU (or the interpreter).

Both are lower bounds on the memory traffic the kernels cause on a GPU (each tensor read or
written once per kernel; caches ignored, which at the paper's shape, 121 MB of state for 160
replicas against an H100's 50 MB of L2, is close). Prints the kernels and bytes per step, the
bytes in units of the state, and the bandwidth-bound floor of a step's time at `--bandwidth`
bytes/s (default 3.0e12: what a device-to-device copy reached on this project's H100 machines,
read and write counted) with the Fig. 3 run's 5e7 steps, next to the floor of an ideal step
that reads and writes positions and velocities once.
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

import bench

PAPER_STEPS = 50_000_000
WRITE_ONLY = {"layer_norms_": {"partial"}, "layer_forces_": {"grad_S", "d_first", "partial_J"}}
"""Arguments of the modeled ops that their kernels write without reading."""


def _tensors(value: object) -> list[torch.Tensor]:
    return [t for t in tree_leaves(value) if isinstance(t, torch.Tensor)]


class TrafficCounter(TorchDispatchMode):
    """Bytes of every tensor argument and result of each non-view aten op, per op name; ops of the
    ``modeled`` namespaces are counted from their schema (arguments read, mutated ones written too)
    and not run."""

    def __init__(self, modeled: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.bytes: Counter[str] = Counter()
        self.kernels: Counter[str] = Counter()
        self.modeled = modeled

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if func.namespace in self.modeled:
            values = dict(zip((a.name for a in func._schema.arguments), args)) | kwargs
            for argument in func._schema.arguments:
                tensors = _tensors(values.get(argument.name))
                written = argument.alias_info is not None and argument.alias_info.is_write
                passes = 1 if argument.name in WRITE_ONLY.get(name, ()) else 1 + written
                self.bytes[name] += passes * sum(t.numel() * t.element_size() for t in tensors)
            self.kernels[name] += 1
            return None
        out = func(*args, **kwargs)
        if not any(r.alias_info is not None and not r.alias_info.is_write for r in func._schema.returns):
            touched = {id(t): t for t in _tensors(list(args) + list(kwargs.values())) + _tensors(out)}
            self.bytes[name] += sum(t.numel() * t.element_size() for t in touched.values())
            self.kernels[name] += 1
        return out


def eager_step(machine: bench.ThermalMachine) -> tuple[TrafficCounter, TrafficCounter]:
    """The counted forces and update of one step of the eager GPU path (machine.backend=torch)."""
    forces, update = TrafficCounter(), TrafficCounter()
    optimizer = machine.make_optimizer(capturable=True)
    machine.integrate(2, optimizer)
    machine.invalidate_forces()
    with forces:
        machine.forces()
    with update:
        optimizer.step()
    return forces, update


def fused_step(machine: bench.ThermalMachine) -> tuple[TrafficCounter, TrafficCounter]:
    """The counted forces and update of one step of the triton backend's path (its Triton ops modeled)."""
    from tdlm_lightning.kernels import triton_support
    from tdlm_lightning.md.fused import _coefficients
    from tdlm_lightning.md.hyper import parse
    from tdlm_lightning.physics.fused_forces import TritonForces

    triton_support.kernels()  # registers torch.ops.tdlm_triton (nothing is compiled)
    forces, update = TrafficCounter(modeled=("tdlm_triton",)), TrafficCounter(modeled=("tdlm_triton",))
    field = TritonForces(machine.state, machine.images, machine.labels)
    with forces:
        _, grads = field(machine.state)
    hp = machine.hparams
    hyper = parse(dict(dt=hp.dt, temperature=hp.temperature, friction=hp.friction, mass=hp.mass,
                       bounds=bench.WALLS, scheme=hp.scheme))
    x = span_of(list(machine.state))
    v, g = torch.empty_like(x), torch.empty_like(x)  # the machine's grads are packed like x
    coefficients = _coefficients(hyper.kick, hyper.drift, hyper.damping, hyper.noise_std, hyper.bounds, x.dtype,
                                 x.device)
    with update:
        torch.ops.tdlm_triton.langevin_step_(x, v, g, None, coefficients, 1, 2, 0, 0, hyper.scheme == "paper", True,
                                             True, hyper.damping != 1.0)
    return forces, update


def span_of(tensors: list[torch.Tensor]) -> torch.Tensor:
    """The flat buffer the packed tensors share (one update call runs over it)."""
    from tdlm_lightning.md.packing import span

    flat = span(tensors)
    if flat is None:
        raise RuntimeError("the machine's tensors are not packed back to back")
    return flat


def report(title: str, counters: tuple[TrafficCounter, TrafficCounter], state_bytes: int, bandwidth: float) -> float:
    """Print one path's traffic; returns its bandwidth-bound hours for 5e7 steps."""
    total = sum(sum(c.bytes.values()) for c in counters)
    kernels = sum(sum(c.kernels.values()) for c in counters)
    floor = total / bandwidth
    print(f"{title}: {kernels} kernels, {total / 1e6:.0f} MB moved = {total / state_bytes:.1f} x the state")
    for part, counter in zip(("forces", "update"), counters):
        moved = sum(counter.bytes.values())
        print(f"  {part}: {sum(counter.kernels.values())} kernels, {moved / state_bytes:.1f} x the state; most: "
              + ", ".join(f"{name} {n / state_bytes:.1f}x" for name, n in counter.bytes.most_common(4)))
    hours = PAPER_STEPS * floor / 3600
    print(f"  bandwidth floor at {bandwidth / 1e12:.1f} TB/s: {floor * 1e6:.0f} us/step, {hours:.1f} h for 5e7 steps")
    return hours


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Print the report; returns per MD step the kernels and bytes of each path, the state's bytes and the hours."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for key, default in (("M", 2000), ("N", 10), ("L", 10), ("replicas", 160)):
        parser.add_argument(f"--{key}", type=int, default=default)
    parser.add_argument("--bandwidth", type=float, default=3.0e12, help="GPU memory bandwidth, bytes/s")
    args = parser.parse_args(argv)
    shape = bench.parse_args(f"--M {args.M} --N {args.N} --L {args.L} --replicas {args.replicas} --device cpu "
                             "--backend torch".split())  # the force kernels a GPU runs
    machine = bench.make_machine(shape)
    state_bytes = sum(t.numel() * t.element_size() for t in machine.state)
    print(f"M={args.M} N={args.N} L={args.L} replicas={args.replicas}: state {state_bytes / 1e6:.1f} MB")
    eager, fused = eager_step(machine), fused_step(machine)
    eager_hours = report("one MD step, eager (machine.backend=torch)", eager, state_bytes, args.bandwidth)
    hours = report("one MD step, fused (machine.backend=triton)", fused, state_bytes, args.bandwidth)
    ideal = 4 * state_bytes / args.bandwidth
    print(f"Fig. 3 (5e7 steps) at {args.bandwidth / 1e12:.1f} TB/s: {eager_hours:.1f} h eager, {hours:.1f} h fused; an ideal "
          f"step moving x and v in and out once: {ideal * 1e6:.0f} us/step, {PAPER_STEPS * ideal / 3600:.1f} h")
    return {"kernels": sum(sum(c.kernels.values()) for c in eager),
            "update_bytes": sum(eager[1].bytes.values()), "fused_update_bytes": sum(fused[1].bytes.values()),
            "fused_kernels": sum(sum(c.kernels.values()) for c in fused), "state_bytes": state_bytes,
            "hours_eager": eager_hours, "hours_fused": hours}


if __name__ == "__main__":
    main()
