"""GPU scaling of the TDLM MD step (UNTESTED: no GPU was available when this was written).

    python benchmarks/gpu_scaling.py [--steps 2000] [--tf32] [--cuda-graph] [--out gpu_scaling.json]

Times ThermalMachine.integrate (forces + LangevinOptimizer, outside Lightning) at the paper's
Fig. 3 shape (M=2000, N=10, L=10, float32 state) for 1, 16, 160 and 600 replicas, then a few
steps at N=1000 (25x the paper's N_max) to show it runs at all. Prints steps/s, replica-steps/s
and the projected wall time of the Fig. 3 run (t* = 5e5 MD time = 5e7 steps of dt = 1e-2):
projection = 5e7 / (steady-state steps/s), i.e. linear in steps, which holds because a step
does the same work at every t and nothing is measured on most steps (measurements are
log-spaced: ~10 per decade, a few hundred in 5e7 steps).

--tf32 lets the matrix products use TF32 tensor cores (the state stays float32).
--cuda-graph replays blocks of `--graph-steps` MD steps from one CUDA graph (the library's
`GraphedSteps`, as `trainer.cuda_graph_steps` in train.py): captured, checked bit for bit against
eager steps, eager with a warning if either fails; each row then also times eager steps on the
same machine first (`eager_steps_per_s`, `graph_speedup`). Neither flag has run on a GPU yet;
`benchmarks/gpu_check.sh` is the prepared device run.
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
    optimizer = machine.make_optimizer()
    if graph_steps:
        machine.graphed_steps = GraphedSteps(graph_steps)
    machine.integrate(20 + (WARMUP_STEPS + graph_steps if graph_steps else 0), optimizer)
    graph = machine.graphed_steps
    path = "eager" if graph is None else (f"eager ({graph.problem})" if graph.problem
                                          else f"cuda graph of {graph_steps} steps")
    torch.cuda.synchronize()
    start = time.perf_counter()
    machine.integrate(steps, optimizer)
    torch.cuda.synchronize()
    return steps / (time.perf_counter() - start), path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--replicas", type=int, nargs="+", default=[1, 16, 160, 600])
    parser.add_argument("--tf32", action="store_true")
    parser.add_argument("--cuda-graph", action="store_true")
    parser.add_argument("--graph-steps", type=int, default=50)
    parser.add_argument("--out", default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    for flag, values in (("--steps", [args.steps]), ("--replicas", args.replicas), ("--graph-steps", [args.graph_steps])):
        if min(values) < 1:
            parser.error(f"{flag} must be >= 1, got {' '.join(map(str, values))}")
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this script is for a GPU (use python benchmarks/bench.py on CPU)")
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}, tf32={args.tf32}")
    rows = []
    for width, replicas_list, steps in ((10, args.replicas, args.steps), (1000, [1], 20)):
        for replicas in replicas_list:
            shape = bench.parse_args(f"--M 2000 --N {width} --L 10 --replicas {replicas} --device cuda".split())
            torch.cuda.reset_peak_memory_stats()
            machine = bench.make_machine(shape)
            eager = steady_rate(machine, steps, 0)[0] if args.cuda_graph else None  # the baseline, same machine
            rate, path = steady_rate(machine, steps, min(args.graph_steps, steps) if args.cuda_graph else 0)
            row = {"M": 2000, "N": width, "L": 10, "replicas": replicas, "steps_per_s": rate,
                   "replica_steps_per_s": rate * replicas, "hours_for_5e7_steps": PAPER_STEPS / rate / 3600,
                   "peak_gb": torch.cuda.max_memory_allocated() / 1e9, "path": path,
                   **({} if eager is None else {"eager_steps_per_s": eager, "graph_speedup": rate / eager})}
            rows.append(row)
            print(json.dumps(row))
            del machine
            torch.cuda.empty_cache()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
