"""Device time of each kernel of the fused MD step against the model, with 4 and 8 warps.

    python benchmarks/kernel_timings.py [--replicas 160] [--steps 50] [--warps default 4 8]
        [--out kernel_timings.json] [--cpu-dry-run]

Runs `--steps` MD steps of ``Simulation.advance`` on the triton backend at the Fig. 3
shape (M = 2000, N = 10, L = 10, float32) under ``torch.profiler``, which reads each kernel's
device time from CUPTI, and sorts the kernels into the model's (`step_traffic.fused_kernels`,
K1 .. K8) by name: the fields and weight-gradient GEMMs (K1, K5; cuBLAS GEMMs count as K1+K5),
pass 1 (K2), pass 2 with the spins' update (K4), the update of the weights (K7), and the small
torch ops (K3, K6, K8). For each it prints microseconds per step, the model's bytes and FLOPs
over that time (GB/s, TFLOP/s) and the measured time over the modeled one. ``--warps 4 8``
launches every Triton kernel of the package with that many warps instead of its own choice
(compiled anew; a variant that fails is reported). The JSON (``--out``) is rewritten after each
warps setting. ``--cpu-dry-run`` runs the flow on CPU at a tiny shape under TRITON_INTERPRET=1
(the operators' CPU times; warps do not apply there).
"""

from __future__ import annotations

import argparse
import json
import re
import traceback
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import torch
from torch.profiler import ProfilerActivity, profile

import bench
import gpu_scaling
import step_traffic

GROUPS = (("K4", r"forces"), ("K2", r"norms"), ("K7", r"step_kernel|langevin_step"), ("K1", r"fields"),
          ("K5", r"weight_gradient"), ("K1+K5", r"gemm|xmma|cutlass|matmul|\bmm\b|addmm"), ("K3+K6+K8", r"."))
"""Model kernel(s) of a device kernel (or, on CPU, an operator), by the first pattern its name matches."""
CPU_OPS = re.compile(r"^(tdlm_triton::|aten::(mm|addmm|sum|sqrt_|reciprocal|nan_to_num_|copy_|add_))")
"""The operators that stand for kernels in a CPU dry run (each launches one)."""


def group_of(name: str) -> str:
    return next(key for key, pattern in GROUPS if re.search(pattern, name))


@contextmanager
def forced_warps(warps: int | None):
    """Every Triton kernel of this package launched with ``warps`` warps (None: as the ops choose)."""
    if warps is None:
        yield
        return
    from triton.runtime.jit import JITFunction

    run = JITFunction.run

    def with_warps(self, *args, **kwargs):
        if self.fn.__module__.startswith("tdlm_lightning."):
            kwargs["num_warps"] = warps
        return run(self, *args, **kwargs)

    with mock.patch.object(JITFunction, "run", with_warps):
        yield


def profile_steps(machine: bench.Simulation, steps: int, warps: int | None, warmup: int) -> dict[str, float]:
    """Seconds per MD step of each kernel (on CPU: of each operator that stands for one), by name."""
    machine.make_optimizer()
    cuda = machine.tensors.S.device.type == "cuda"
    with forced_warps(warps):
        machine.advance(warmup)  # compiles what the warps setting needs
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
        with profile(activities=activities) as prof:
            machine.advance(steps)
            if cuda:
                torch.cuda.synchronize()
    times = {}
    for event in prof.key_averages():
        if cuda and event.device_type == torch.autograd.DeviceType.CUDA:
            times[event.key] = event.self_device_time_total * 1e-6 / steps
        elif not cuda and CPU_OPS.match(event.key):
            times[event.key] = event.cpu_time_total * 1e-6 / steps
    return times


def compare(times: dict[str, float], kernels: list, gpu: step_traffic.Gpu, host: step_traffic.Host) -> list[dict]:
    """One row per model group: measured and modeled us per step, GB/s and TFLOP/s at the measured time."""
    measured, names = defaultdict(float), defaultdict(list)
    for name, seconds in times.items():
        measured[group_of(name)] += seconds
        names[group_of(name)].append(name[:60])
    model = {k.key: k for k in kernels}
    rows = []
    for group in sorted(measured, key=lambda g: g.split("+")[0]):
        members = [model[key] for key in group.split("+") if key in model]
        seconds = measured[group]
        modeled = sum(k.time(gpu, host)[0] for k in members)
        moved, flops = sum(k.bytes for k in members), sum(k.flops for k in members)
        rows.append({"kernels": group, "names": names[group], "us": seconds * 1e6, "model_us": modeled * 1e6,
                     "time_vs_model": seconds / modeled if modeled else None,
                     "gb_per_s": moved / seconds / 1e9 if seconds else None,
                     "tflop_per_s": flops / seconds / 1e12 if seconds else None})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--replicas", type=int, default=gpu_scaling.FIG3_REPLICAS)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--warps", nargs="+", default=["default", "4", "8"], help="default or a number of warps")
    parser.add_argument("--model-gpu", choices=("h100", "h200"))
    parser.add_argument("--out", type=Path)
    parser.add_argument("--cpu-dry-run", action="store_true")
    args = parser.parse_args(argv)
    if not all(w == "default" or w.isdigit() for w in args.warps) or min(args.replicas, args.steps) < 1:
        parser.error("--warps takes 'default' or numbers of warps; --replicas and --steps must be >= 1")
    device, shape = ("cpu", gpu_scaling.DRY_SHAPE) if args.cpu_dry_run else ("cuda", gpu_scaling.FIG3_SHAPE)
    if device == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device is available (--cpu-dry-run checks the flow on CPU)")
    name = torch.cuda.get_device_name() if device == "cuda" else "CPU (dry run)"
    gpu = {"h100": step_traffic.H100, "h200": step_traffic.H200}.get(args.model_gpu or "") or (
        step_traffic.gpu_named(name) or step_traffic.H100)
    machine = gpu_scaling.make(shape, args.replicas, "triton", device)
    precision, pixels = gpu_scaling.first_layer(machine)
    kernels = step_traffic.fused_kernels(args.replicas, **shape, first_layer=precision, gemm_pixels=pixels)
    host = step_traffic.Host()
    result = {"device": name, "model": gpu.name, "replicas": args.replicas, **shape, "first_layer": precision,
              "settings": {}}
    print(f"{name}: {args.replicas} replicas, M={shape['M']} N={shape['N']} L={shape['L']}, first layer "
          f"{precision} over {pixels} pixels; model: {gpu.name}", flush=True)
    for setting in args.warps:
        warps = None if setting == "default" else int(setting)
        try:
            rows = compare(profile_steps(machine, args.steps, warps, 1 if args.cpu_dry_run else 3), kernels, gpu, host)
        except Exception as error:  # noqa: BLE001 - a failed setting is reported and the next one runs
            traceback.print_exc()
            result["settings"][setting] = {"error": f"{type(error).__name__}: {error}"[:500]}
            print(f"warps {setting}: FAILED {type(error).__name__}: {error}"[:300], flush=True)
        else:
            result["settings"][setting] = rows
            print(f"warps {setting}:", flush=True)
            for row in rows:
                ratio = "-" if row["time_vs_model"] is None else f"{row['time_vs_model']:.2f}x"
                print(f"  {row['kernels']:9s} {row['us']:9.1f} us/step (model {row['model_us']:7.1f}, time {ratio}) "
                      f"{row['gb_per_s'] or 0:8.1f} GB/s {row['tflop_per_s'] or 0:7.2f} TFLOP/s  "
                      + ", ".join(row["names"][:3]), flush=True)
        if args.out is not None:
            args.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
