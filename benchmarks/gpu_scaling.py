"""GPU scaling of the TDLM MD step on each backend (not yet run on a GPU).

    python benchmarks/gpu_scaling.py [--steps 300] [--backends triton torch] [--tf32] [--cuda-graph]
        [--out gpu_scaling.json]

Times ThermalMachine.integrate (forces + LangevinOptimizer, outside Lightning) at the paper's
Fig. 3 shape (M=2000, N=10, L=10, float32 state) for 16, 160 and 600 replicas, then at N = 40,
100 and 1000 (`--widths`, 16 replicas, fewer steps), on each backend of `--backends`: `triton`
(the fused Triton step; `TritonForces` up to N = 64, the cuBLAS forces beyond) and `torch`
(the eager path). Prints steps/s, replica-steps/s and the projected wall time of the Fig. 3
run (t* = 5e5 MD time = 5e7 steps of dt = 1e-2): projection = 5e7 / (steady-state steps/s),
i.e. linear in steps, which holds because a step does the same work at every t and nothing is
measured on most steps (measurements are log-spaced: ~10 per decade, a few hundred in 5e7
steps). The last line is that projection at 160 replicas, with the GPU's name.

--tf32 lets the torch path's matrix products use TF32 tensor cores (the state stays float32;
the Triton kernels' products are IEEE float32 always). --cuda-graph replays the torch path's
steps in blocks of `--graph-steps` MD steps from one CUDA graph (the library's `GraphedSteps`,
as `trainer.cuda_graph_steps` in train.py): captured, checked bit for bit against eager steps,
eager with a warning if either fails; such a row also times eager steps on the same machine
first (`eager_steps_per_s`, `graph_speedup`). `benchmarks/gpu_check.sh` is the prepared device run.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import bench
from tdlm_lightning.lightning.cuda_graph import WARMUP_STEPS, GraphedSteps

PAPER_STEPS = 50_000_000


def steady_rate(machine: bench.ThermalMachine, steps: int, graph_steps: int) -> tuple[float, str]:
    """Steady-state MD steps per second (after a warm-up, and the capture when graphed), and which path ran."""
    optimizer = machine.make_optimizer()  # fused on triton, capturable on torch
    if graph_steps:
        machine.graphed_steps = GraphedSteps(graph_steps)
    machine.integrate(20 + (WARMUP_STEPS + graph_steps if graph_steps else 0), optimizer)
    graph = machine.graphed_steps
    path = "fused" if optimizer.fused else "eager"
    if graph is not None:
        path = f"eager ({graph.problem})" if graph.problem else f"cuda graph of {graph_steps} steps"
    torch.cuda.synchronize()
    start = time.perf_counter()
    machine.integrate(steps, optimizer)
    torch.cuda.synchronize()
    machine.graphed_steps = None
    return steps / (time.perf_counter() - start), path


def measure(backend: str, width: int, replicas: int, steps: int, args: argparse.Namespace) -> dict:
    """One row: the steady rate of a fresh machine, its projection and memory."""
    shape = bench.parse_args(f"--M 2000 --N {width} --L 10 --replicas {replicas} --device cuda "
                             f"--backend {backend}".split())
    torch.cuda.reset_peak_memory_stats()
    machine = bench.make_machine(shape)
    graphed = args.cuda_graph and backend == "torch"
    eager = steady_rate(machine, steps, 0)[0] if graphed else None  # the baseline, same machine
    rate, path = steady_rate(machine, steps, min(args.graph_steps, steps) if graphed else 0)
    row = {"backend": machine.backend_choice.name, "forces": type(machine.force_field()).__name__,
           "M": 2000, "N": width, "L": 10, "replicas": replicas, "steps_per_s": rate,
           "replica_steps_per_s": rate * replicas, "hours_for_5e7_steps": PAPER_STEPS / rate / 3600,
           "peak_gb": torch.cuda.max_memory_allocated() / 1e9, "path": path,
           **({} if eager is None else {"eager_steps_per_s": eager, "graph_speedup": rate / eager})}
    del machine
    torch.cuda.empty_cache()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--replicas", type=int, nargs="+", default=[16, 160, 600])
    parser.add_argument("--widths", type=int, nargs="*", default=[40, 100, 1000], help="N at 16 replicas")
    parser.add_argument("--backends", nargs="+", choices=("triton", "torch"), default=["triton", "torch"])
    parser.add_argument("--tf32", action="store_true")
    parser.add_argument("--cuda-graph", action="store_true")
    parser.add_argument("--graph-steps", type=int, default=50)
    parser.add_argument("--out", default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    for flag, values in (("--steps", [args.steps]), ("--replicas", args.replicas), ("--widths", args.widths or [1]),
                         ("--graph-steps", [args.graph_steps])):
        if min(values) < 1:
            parser.error(f"{flag} must be >= 1, got {' '.join(map(str, values))}")
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this script is for a GPU (use python benchmarks/bench.py on CPU)")
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    device = {"gpu": torch.cuda.get_device_name(), "memory_gb": torch.cuda.get_device_properties(0).total_memory / 1e9,
              "torch": torch.__version__, "tf32": args.tf32}
    print(json.dumps(device))
    rows = []
    for backend in args.backends:
        shapes = [(10, r, args.steps) for r in args.replicas]
        shapes += [(w, 16, max(5, args.steps // (10 if w >= 1000 else 2))) for w in args.widths]
        for width, replicas, steps in shapes:
            rows.append(measure(backend, width, replicas, steps, args))
            print(json.dumps(rows[-1]))
    for row in rows:
        if (row["N"], row["replicas"]) == (10, 160):
            print(f"Fig. 3 projection (M=2000 N=10 L=10, 160 replicas, 5e7 steps) on {device['gpu']}, backend "
                  f"{row['backend']} ({row['path']}): {row['hours_for_5e7_steps']:.2f} h at {row['steps_per_s']:.0f} "
                  "steps/s (measured)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": device, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
