"""How close the CPU step runs to this machine's limits: a roofline of each compiled kernel.

`bench.py` runs it (``--skip r`` leaves it out). In the same run it measures the machine's two
limits at the benchmark's thread count:
  * the attainable arithmetic rate: a large ``torch.mm`` in the machine's dtype (fp32 by
    default; 2 n^3 operations, a fused multiply-add counting as two);
  * the copy bandwidth: ``copy_`` of a buffer four times the last-level cache (bytes read plus
    bytes written);
then counts, from the shapes, each kernel's operations and the bytes it must move per MD step
(every array it reads read once, every array it writes written once: what a perfect cache
would leave), times each kernel alone on the machine's own buffers, and prints the kernel's
achieved fraction of the limit that binds it: the larger of ops / rate and bytes / bandwidth,
divided by the measured time.

Counting: each basic operation on one value is one operation (an add, a multiply, a compare, a
bitwise or integer operation, a conversion, a division, a square root), a fused multiply-add
two, as in the rate of the matrix product, so a kernel of adds and logic (tanh, Box-Muller,
Philox) reaches at most half the rate on a CPU with two FMA pipes: the fractions are honest
lower bounds. Philox4x32-10: per block and round two 32 x 32 -> 64-bit products, two shifts
and four exclusive ors (20 per value); Box-Muller 74 per pair of values (philox.h); the
update's kick, two drifts with the walls' test and the thermostat 17 per value; tanh 33
(tanh.h), the residual, its square in double and the backward's g and d 8 more per value.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch

from tdlm_lightning.md import fused
from tdlm_lightning.md.hyper import parse

PHILOX_OPS, BOX_MULLER_OPS, UPDATE_OPS = 20, 37, 17  # per value
TANH_OPS, LAYER_VALUE_OPS = 33, 8  # per value of a layer: tanh; residual, square, g and d
MATMUL_SIZE = 2048
COPY_BYTES = 4 * 32 * 2**20  # four times this EPYC's 32 MiB L3


@dataclass(frozen=True)
class Limits:
    """The machine's attainable rates: operations/s (fp32 matrix product) and bytes/s (copy)."""

    ops_per_s: float
    bytes_per_s: float


@dataclass(frozen=True)
class Work:
    """What a kernel must do per MD step: operations and bytes moved (read + written)."""

    ops: float
    bytes: float


def best_time(fn: Any, repeats: int, calls: int = 1) -> float:
    """The least wall seconds of one call of fn over ``repeats`` rounds of ``calls`` calls."""
    fn()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def measure_limits(dtype: torch.dtype = torch.float32, repeats: int = 5, size: int = MATMUL_SIZE,
                   copy_bytes: int = COPY_BYTES) -> Limits:
    """This machine's matrix-product rate in ``dtype`` and its copy bandwidth, on torch's current threads."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    out = torch.empty(size, size, dtype=dtype)
    mm = best_time(lambda: torch.mm(a, b, out=out), repeats)
    source = torch.ones(copy_bytes // 4)
    target = torch.empty_like(source)
    copy = best_time(lambda: target.copy_(source), repeats)
    return Limits(2 * size**3 / mm, 2 * copy_bytes / copy)


def step_work(machine: Any) -> dict[str, Work]:
    """Operations and compulsory bytes per MD step of each native kernel on this machine."""
    S, J_in, J_mid, J_out = machine.state
    n_hidden, R, N, M = S.shape
    width = S.element_size()
    n_out, n_pixels = J_out.shape[1], J_in.shape[2]
    C = R * N
    dof = sum(t.numel() for t in machine.state)
    products = R * (n_hidden - 1) * 2 * N * N * M + R * 2 * n_out * N * M  # one of J x, J^T d, d x^T
    values = R * (n_hidden * N + n_out) * M  # values of every layer's fields
    layer = Work(3 * products + values * (TANH_OPS + LAYER_VALUE_OPS) + R * n_hidden * N * M,
                 width * (2 * S.numel() + 2 * C * M + n_out * M + J_mid.numel() + J_out.numel()))
    forces = machine.force_field()
    marked = getattr(forces, "marked", None)
    if marked is not None:
        marks = marked.image_pixels.numel()  # one row of C values gathered per mark, each way
        first = Work(2 * marks * C + 3 * C * (M + n_pixels) + 2 * C * n_pixels + C * M,
                     width * (2 * J_in.numel() + 2 * C * M) + 8 * marks + 8 * (M + n_pixels + 2))
    else:
        first = Work(2 * 2 * C * n_pixels * M, width * (2 * J_in.numel() + 2 * C * M + M * n_pixels))
    noise = PHILOX_OPS + BOX_MULLER_OPS
    return {"first layer": first, "layer kernel": layer, "forces": combined(first, layer),
            "noise": Work(dof * noise, width * dof), "update": Work(dof * (noise + UPDATE_OPS), 5 * width * dof)}


def combined(*works: Work) -> Work:
    """The work of kernels run one after another."""
    return Work(sum(w.ops for w in works), sum(w.bytes for w in works))


def kernel_times(machine: Any, optimizer: torch.optim.Optimizer, repeats: int) -> dict[str, float]:
    """Wall seconds per MD step of each kernel alone, on the machine's buffers (native backend)."""
    forces = machine.force_field()
    state = machine.state
    S, J_in, J_mid, J_out = state
    g = forces.grads
    calls = max(1, int(2e6 // sum(t.numel() for t in state)))
    times = {"forces": best_time(lambda: forces(state), repeats, calls),
             "layer kernel": best_time(lambda: torch.ops.tdlm.layer_forces(
                 S, J_mid, J_out, forces.labels_t, forces.fields, g.S, g.J_mid, g.J_out, forces.scratch, forces.norms,
                 True), repeats, calls)}
    times["first layer"] = max(times["forces"] - times["layer kernel"], 0.0)
    hyper = parse(optimizer.param_groups[0])
    flat = torch.cat([p.detach().reshape(-1) for p in machine.state])
    x, v, grad = flat.clone(), torch.zeros_like(flat), torch.zeros_like(flat)
    times["update"] = best_time(lambda: fused.langevin_step_(
        x, v, grad, scheme=hyper.scheme, kick=hyper.kick, drift=hyper.drift, damping=hyper.damping,
        philox=(1, 2, 3, 0), noise_std=hyper.noise_std, bounds=hyper.bounds), repeats, calls)
    times["noise"] = best_time(lambda: fused.philox_normal_(v, 0, 3, (1, 2)), repeats, calls)
    return times


def fraction(work: Work, seconds: float, limits: Limits) -> tuple[float, str]:
    """The achieved fraction of the binding limit and its name ("compute" or "memory")."""
    compute, memory = work.ops / limits.ops_per_s, work.bytes / limits.bytes_per_s
    return max(compute, memory) / seconds, "compute" if compute >= memory else "memory"


def report(machine: Any, optimizer: torch.optim.Optimizer, step_seconds: float, repeats: int = 5,
           limits: Limits | None = None) -> dict[str, float]:
    """Print the roofline table (the kernels and the whole step) and return each achieved fraction."""
    limits = limits or measure_limits(machine.tensors.S.dtype, repeats)
    work, times = step_work(machine), kernel_times(machine, optimizer, repeats)
    work["whole step"] = combined(work["forces"], work["update"])
    times["whole step"] = step_seconds
    print(f"roofline: matrix product {limits.ops_per_s / 1e9:.1f} G op/s ({str(machine.tensors.S.dtype)[6:]}), copy "
          f"{limits.bytes_per_s / 1e9:.1f} GB/s ({torch.get_num_threads()} threads; an FMA counts two operations)")
    print(f"  {'kernel':14s} {'us/step':>9s} {'M op':>9s} {'MB':>8s} {'G op/s':>8s} {'GB/s':>7s}  binding  achieved")
    fractions = {}
    for name in ("first layer", "layer kernel", "forces", "noise", "update", "whole step"):
        w, t = work[name], times[name]
        if t <= 0:
            continue
        fractions[name], bound = fraction(w, t, limits)
        print(f"  {name:14s} {t * 1e6:9.0f} {w.ops / 1e6:9.1f} {w.bytes / 1e6:8.2f} {w.ops / t / 1e9:8.1f} "
              f"{w.bytes / t / 1e9:7.1f}  {bound:7s}  {100 * fractions[name]:5.1f}%")
    print("  (first layer = forces - layer kernel; noise = the philox fill alone; update = the Langevin step "
          "with its noise; whole step = (b))")
    return fractions
