"""MD steps/s of the TDLM step on a GPU against the model's prediction, replica count by replica count.

    python benchmarks/gpu_scaling.py [--replicas 16 40 80 160 600] [--backends triton torch] [--cuda-graph]
        [--graph-steps 100] [--steps 300] [--train-path] [--out gpu_scaling.json] [--cpu-dry-run]

Times ``Simulation.advance`` (forces + LangevinOptimizer, outside Lightning) at the paper's
Fig. 3 shape (M = 2000, N = 10, L = 10, float32 state, the embedded 0/1 images) for each replica
count and backend: ``triton`` (the fused step) and ``torch`` (the eager path). With
``--cuda-graph`` every row times eager steps first and then, on the same machine, blocks of
``--graph-steps`` steps replayed from one CUDA graph (`GraphedSteps`, as ``trainer.cuda_graph_steps``:
captured, checked bit for bit against eager steps, eager with a warning where either fails).
``--train-path`` times the whole ``train.py`` path instead (`bench.bench_train_path`; needs Hydra).

Each row prints the measured rate next to the model's (`step_traffic`, for the GPU at hand: an
H100 SXM or H200; ``--model-gpu`` names one for any other) and their ratio, measured time over
modeled time; the JSON (``--out``) is rewritten after every row. The Fig. 3 projection (5e7
steps / the steady rate) is printed as soon as the 160-replica row is measured.
``--cpu-dry-run`` runs the same flow on CPU at a tiny shape (the triton backend under
TRITON_INTERPRET=1), to check the script, not to time anything.
"""

from __future__ import annotations

import argparse
import json
import traceback
from pathlib import Path

import torch

import bench
import step_traffic
from tdlm_lightning.simulation.cuda_graph import WARMUP_STEPS, GraphedSteps

FIG3_SHAPE = dict(M=2000, N=10, L=10)
DRY_SHAPE = dict(M=64, N=4, L=3)
FIG3_REPLICAS = 160


def make(shape: dict, replicas: int, backend: str, device: str, graph_steps: int = 0) -> bench.Simulation:
    return bench.make_simulation(bench.parse_args(
        f"--M {shape['M']} --N {shape['N']} --L {shape['L']} --replicas {replicas} --device {device} "
        f"--backend {backend} --cuda-graph-steps {graph_steps}".split()))


def steady_rate(machine: bench.Simulation, steps: int, graph_steps: int, warmup: int) -> tuple[float, str]:
    """Steady-state MD steps per second (after a warm-up and, when graphed, the capture), and which path ran."""
    optimizer = machine.make_optimizer()
    machine.graphed_steps = GraphedSteps(graph_steps) if graph_steps else None
    machine.advance(warmup + (WARMUP_STEPS + graph_steps if graph_steps else 0))
    graph = machine.graphed_steps
    path = "fused" if optimizer.fused else "eager"
    if graph is not None:
        path = f"eager ({graph.problem})" if graph.problem else f"cuda graph of {graph_steps} steps"
    seconds = bench.timed(lambda: machine.advance(steps), machine.tensors.S.device)
    machine.graphed_steps = None
    return steps / seconds, path


def first_layer(machine: bench.Simulation) -> tuple[str, int]:
    """How the machine's first layer runs (split bf16 or fp32 GEMMs) and over how many pixels."""
    first = getattr(machine.force_field(), "first", None)
    if type(first).__name__ == "SplitFirstLayer":
        return "split", first.n_varying
    varying = getattr(first, "varying", None)
    return "fp32", step_traffic.PIXELS if varying is None else varying.numel()


def model_kernels(machine: bench.Simulation, backend: str, shape: dict, replicas: int) -> list:
    """The model's kernels of one step of this machine: the fused path's, or the eager path counted on it."""
    if backend == "torch":
        return step_traffic.eager_kernels(machine)
    precision, pixels = first_layer(machine)
    return step_traffic.fused_kernels(replicas, **shape, first_layer=precision, gemm_pixels=pixels)


def measure(backend: str, replicas: int, args: argparse.Namespace, gpu: step_traffic.Gpu) -> dict:
    """One row: the steady rates (eager, then graphed on the same machine), the model's, the ratios."""
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    machine = make(args.shape, replicas, backend, args.device)
    host = step_traffic.Host(graph_steps=args.graph_steps)
    kernels = model_kernels(machine, backend, args.shape, replicas)
    row = {"backend": machine.backend_choice.name, "forces": type(machine.force_field()).__name__,
           **args.shape, "replicas": replicas, "first_layer": first_layer(machine)[0]}
    for graphed in (False, True) if args.cuda_graph else (False,):
        rate, path = steady_rate(machine, args.steps, args.graph_steps if graphed else 0, args.warmup)
        model = 1 / step_traffic.step_time(kernels, gpu, host, graphed)
        key = "graphed" if graphed else "eager"
        row |= {f"{key}_path": path, f"{key}_steps_per_s": rate, f"{key}_model_steps_per_s": model,
                f"{key}_time_vs_model": model / rate}
    if args.device == "cuda":
        row["peak_gb"] = torch.cuda.max_memory_allocated() / 1e9
    return row


def train_path_row(backend: str, replicas: int, args: argparse.Namespace, gpu: step_traffic.Gpu) -> dict:
    """One row of the train.py path (build_run/execute), with CUDA graphs where --cuda-graph."""
    graph_steps = args.graph_steps if args.cuda_graph else 0
    shape = args.shape
    bench_args = bench.parse_args(f"--M {shape['M']} --N {shape['N']} --L {shape['L']} --replicas {replicas} --device "
                                  f"{args.device} --backend {backend} --cuda-graph-steps {graph_steps}".split())
    machine = bench.make_simulation(bench_args)
    kernels = model_kernels(machine, backend, shape, replicas)
    del machine
    rate = 1 / bench.bench_train_path(bench_args, args.steps)
    model = 1 / step_traffic.step_time(kernels, gpu, step_traffic.Host(graph_steps=args.graph_steps), bool(graph_steps))
    return {"backend": backend, "path": "train.py" + (f", cuda_graph_steps={graph_steps}" if graph_steps else ""),
            **shape, "replicas": replicas, "train_steps_per_s": rate, "train_model_steps_per_s": model,
            "train_time_vs_model": model / rate}


def describe(row: dict) -> str:
    """The row's rates against the model's, one line."""
    if "error" in row:
        return f"{row['backend']} R={row['replicas']}: FAILED {row['error']}"
    parts = [f"{row['backend']} R={row['replicas']}"]
    for key in ("eager", "graphed", "train"):
        if f"{key}_steps_per_s" in row:
            rate, model, ratio = (row[f"{key}_{n}"] for n in ("steps_per_s", "model_steps_per_s", "time_vs_model"))
            parts.append(f"{key} {rate:9.1f} steps/s (model {model:9.1f}, time {ratio:.2f}x the model's; "
                         f"{row.get(f'{key}_path', row.get('path'))})")
    return " | ".join(parts)


def projection(row: dict, gpu_name: str, model_name: str) -> str:
    key = "graphed" if "graphed_steps_per_s" in row else ("eager" if "eager_steps_per_s" in row else "train")
    rate, model = row[f"{key}_steps_per_s"], row[f"{key}_model_steps_per_s"]
    hours = step_traffic.PAPER_STEPS / rate / 3600
    return (f"Fig. 3 projection (M=2000 N=10 L=10, {FIG3_REPLICAS} replicas, 5e7 steps) on {gpu_name}, backend "
            f"{row['backend']} ({key}): {hours:.2f} h measured at {rate:.0f} steps/s; the model ({model_name}) "
            f"{step_traffic.PAPER_STEPS / model / 3600:.2f} h; measured time {model / rate:.2f}x the model's")


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--replicas", type=int, nargs="+", default=None, help="default 16 40 80 160 600")
    parser.add_argument("--backends", nargs="+", choices=("triton", "torch"), default=["triton", "torch"])
    parser.add_argument("--steps", type=int, default=300, help="MD steps timed per row")
    parser.add_argument("--cuda-graph", action="store_true", help="also time graphed steps in each row")
    parser.add_argument("--graph-steps", type=int, default=None,
                        help=f"MD steps per graph (default {step_traffic.Host.graph_steps}; 2 in a dry run)")
    parser.add_argument("--train-path", action="store_true", help="time the train.py path instead")
    parser.add_argument("--model-gpu", choices=("h100", "h200"), help="the GPU to model (default: the one at hand)")
    parser.add_argument("--out", type=Path, default=None, help="the rows as JSON, rewritten after every row")
    parser.add_argument("--cpu-dry-run", action="store_true", help="the flow on CPU at a tiny shape (no timing)")
    args = parser.parse_args(argv)
    args.device = "cpu" if args.cpu_dry_run else "cuda"
    args.shape = DRY_SHAPE if args.cpu_dry_run else FIG3_SHAPE
    if args.replicas is None:
        args.replicas = [2, 4] if args.cpu_dry_run else [16, 40, 80, FIG3_REPLICAS, 600]
    if args.graph_steps is None:
        args.graph_steps = 2 if args.cpu_dry_run else step_traffic.Host.graph_steps
    args.warmup = 1 if args.cpu_dry_run else 10
    if min(args.replicas + [args.steps, args.graph_steps]) < 1:
        parser.error("--replicas, --steps and --graph-steps must be >= 1")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device is available (--cpu-dry-run checks the flow on CPU)")
    return args


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse(argv)
    gpu_name = torch.cuda.get_device_name() if args.device == "cuda" else "CPU (dry run)"
    named = {"h100": step_traffic.H100, "h200": step_traffic.H200}.get(args.model_gpu or "")
    gpu = named or step_traffic.gpu_named(gpu_name) or step_traffic.H100
    model_name = gpu.name + ("" if named or step_traffic.gpu_named(gpu_name) else ", not the GPU at hand")
    device = {"gpu": gpu_name, "model": model_name, "torch": torch.__version__, "shape": args.shape,
              "steps": args.steps, "graph_steps": args.graph_steps if args.cuda_graph else 0}
    print(json.dumps(device), flush=True)
    rows = []
    for backend in args.backends:
        for replicas in args.replicas:
            try:
                row = (train_path_row if args.train_path else measure)(backend, replicas, args, gpu)
            except Exception as error:  # noqa: BLE001 - a failed row is reported and the next one runs
                traceback.print_exc()
                row = {"backend": backend, "replicas": replicas, "error": f"{type(error).__name__}: {error}"[:500]}
            rows.append(row)
            print(describe(row), flush=True)
            if args.out is not None:
                args.out.write_text(json.dumps({"device": device, "rows": rows}, indent=1))
            if replicas == FIG3_REPLICAS and args.shape == FIG3_SHAPE and "error" not in row:
                print(projection(row, gpu_name, model_name), flush=True)
    return rows


if __name__ == "__main__":
    main()
