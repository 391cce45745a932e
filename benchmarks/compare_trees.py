"""Time `integrate` in this tree and in another checkout, alternating, and print the ratio.

    git worktree add /tmp/base <commit>
    python benchmarks/compare_trees.py --baseline /tmp/base [--rounds 4] [--M 200 --replicas 2 --steps 600]

Each round runs one fresh process per tree (baseline first), which builds the benchmark's
machine (`tdlm_lightning.bench.make_machine`, seed 0), integrates 20 warm-up steps and then
`--steps` steps three times, and reports the best wall and main-thread CPU time per step.
The CPU time leaves out the time a shared virtual machine loses its CPU to others, so it is
the number to compare; the medians over rounds give the speed-up. The processes run from a
scratch directory with the tree first on PYTHONPATH, so each really imports its own package
(from a repository root, ``python -m`` would import that root's package instead).

With ``--force-path-only`` the comparison runs in this process instead: the baseline's
``tdlm_lightning/hamiltonian.py`` is loaded beside this tree's, and one machine and optimizer
integrate ``--steps`` steps with each force path in turn, ``--rounds`` times. Only a change in
the force path is measured, without the differences between processes (memory placement,
the other tenants' load at the time) that dominate small changes in the default mode.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
MEASURE = """
import json, sys, time, torch
from tdlm_lightning.bench import make_machine, parse_args
args = parse_args(sys.argv[1:])
torch.set_num_threads(args.threads or 1)
torch.manual_seed(0)
machine = make_machine(args)
optimizer = machine.make_optimizer()
machine.integrate(20, optimizer)
wall = cpu = float("inf")
for _ in range(3):
    start, start_cpu = time.perf_counter(), time.thread_time()
    machine.integrate(args.steps, optimizer)
    wall, cpu = min(wall, time.perf_counter() - start), min(cpu, time.thread_time() - start_cpu)
print(json.dumps({"wall_us": 1e6 * wall / args.steps, "cpu_us": 1e6 * cpu / args.steps}))
"""


def measure(tree: Path, bench_args: list[str], scratch: str) -> dict[str, float]:
    """One fresh process importing ``tree``'s package: best wall and CPU microseconds per step."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-c", MEASURE, *bench_args], cwd=scratch, env=env,
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare_processes(baseline: Path, rounds: int, bench_args: list[str]) -> dict[str, list[float]]:
    """Main-thread CPU microseconds per step, one fresh process per tree and round (baseline first)."""
    times: dict[str, list[float]] = {"baseline": [], "this tree": []}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(rounds):
            for name, tree in (("baseline", baseline), ("this tree", HERE)):
                result = measure(tree, bench_args, scratch)
                times[name].append(result["cpu_us"])
                print(f"round {round_ + 1}: {name:9s} {result['cpu_us']:9.0f} us/step main-thread CPU "
                      f"({result['wall_us']:.0f} wall)", flush=True)
    return times


def compare_force_paths(baseline: Path, rounds: int, bench_args: list[str]) -> dict[str, list[float]]:
    """Main-thread CPU microseconds per step of this tree's `integrate` with the baseline's and
    this tree's `analytic_forces`, interleaved on one machine and optimizer."""
    sys.path.insert(0, str(HERE))  # this tree's package, whatever else is installed
    import torch

    from tdlm_lightning import bench, hamiltonian

    spec = importlib.util.spec_from_file_location("baseline_hamiltonian", baseline / "tdlm_lightning" / "hamiltonian.py")
    baseline_hamiltonian = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(baseline_hamiltonian)
    args = bench.parse_args(bench_args)
    torch.set_num_threads(args.threads or 1)
    torch.manual_seed(0)
    machine = bench.make_machine(args)
    optimizer = machine.make_optimizer()
    paths = {name: (module.analytic_forces, module.ForceBuffers(machine.state, machine.images, machine.labels))
             for name, module in (("baseline", baseline_hamiltonian), ("this tree", hamiltonian))}
    times: dict[str, list[float]] = {name: [] for name in paths}
    for round_ in range(rounds):
        for name, (forces, buffers) in paths.items():
            machine._force_fn, machine._force_buffers = forces, buffers
            machine.invalidate_forces()
            machine.integrate(3, optimizer)  # warm-up with this path
            start = time.thread_time()
            machine.integrate(args.steps, optimizer)
            times[name].append(1e6 * (time.thread_time() - start) / args.steps)
            print(f"round {round_ + 1}: {name:9s} {times[name][-1]:9.0f} us/step main-thread CPU (force path only)",
                  flush=True)
    return times


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", type=Path, required=True, help="another checkout of this repository")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--force-path-only", action="store_true",
                        help="compare only hamiltonian.py, in this process (see the module docstring)")
    args, bench_args = parser.parse_known_args(argv)
    if not (args.baseline / "tdlm_lightning" / "bench.py").is_file():
        parser.error(f"--baseline {args.baseline}: no tdlm_lightning/bench.py there")
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.force_path_only:
        times = compare_force_paths(args.baseline.resolve(), args.rounds, bench_args)
    else:
        times = compare_processes(args.baseline.resolve(), args.rounds, bench_args)
    base, new = (statistics.median(times[k]) for k in ("baseline", "this tree"))
    print(f"median main-thread CPU per step: baseline {base:.0f} us, this tree {new:.0f} us: {base / new:.2f}x")
    return base / new


if __name__ == "__main__":
    main()
