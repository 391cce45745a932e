"""Time the MD steps in this tree and in another checkout, alternating, and print the ratio.

    git worktree add /tmp/base <commit>
    python benchmarks/compare_trees.py --baseline /tmp/base [--rounds 4] [--M 200 --replicas 2 --steps 600]
    python benchmarks/compare_trees.py --baseline /tmp/base --table [--rounds 2]

Each round runs one fresh process per tree (baseline first), which builds the benchmark's
simulation (`make_simulation` of the tree's benchmark, `make_machine` in older trees; seed 0),
integrates 20 warm-up steps and then `--steps` steps three times, and reports the best wall and main-thread CPU time per step.
With ``--table`` each process does so for every shape of the scaling table (`scaling.py`: M,
N, the replicas and the dtype varied one at a time), with as many steps as fill about half a
second, and the ratio is printed per shape. With one thread the main thread's CPU time leaves
out the time a shared virtual machine loses its CPU to others, so it is the number to compare;
with two, a thread that waits for the other spins, so wall and CPU time both carry the other
tenants' load: compare medians over rounds. The processes run from a scratch directory with
the tree first on PYTHONPATH, so each really imports its own package. The benchmark module is
``benchmarks/bench.py`` (or, in older trees, ``tdlm_lightning/bench.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parents[1]
MEASURE = """
import json, os, sys, time, torch
sys.path.append(os.path.join(os.environ["PYTHONPATH"], "benchmarks"))
try:
    import bench
except ImportError:
    from tdlm_lightning import bench
for run in json.loads(sys.argv[1]):
    args = bench.parse_args(run["argv"])
    torch.set_num_threads(args.threads or 1)
    torch.manual_seed(0)
    if hasattr(bench, "make_simulation"):
        simulation = bench.make_simulation(args)
        simulation.make_optimizer()
        advance = simulation.advance
    else:  # a tree from before the Simulation: the machine's integrate with its optimizer
        machine = bench.make_machine(args)
        optimizer = machine.make_optimizer()
        advance = lambda n: machine.integrate(n, optimizer)
    advance(2 if run["seconds"] else 20)
    steps = args.steps
    if run["seconds"]:  # as many steps as fill that time
        start = time.perf_counter()
        advance(2)
        steps = max(2, int(run["seconds"] / max((time.perf_counter() - start) / 2, 1e-6)))
    wall = cpu = float("inf")
    for _ in range(3):
        start, start_cpu = time.perf_counter(), time.thread_time()
        advance(steps)
        wall, cpu = min(wall, time.perf_counter() - start), min(cpu, time.thread_time() - start_cpu)
    print(json.dumps({"wall_us": 1e6 * wall / steps, "cpu_us": 1e6 * cpu / steps}), flush=True)
"""


Run = dict[str, Any]
"""One timing: "argv", the benchmark's arguments, and "seconds", the time its steps fill (0: --steps)."""


def measure(tree: Path, runs: list[Run], scratch: str) -> list[dict[str, float]]:
    """One fresh process importing ``tree``'s package: best wall and CPU microseconds per step of each run."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-c", MEASURE, json.dumps(runs)], cwd=scratch, env=env,
                          capture_output=True, text=True, check=True)
    return [json.loads(line) for line in done.stdout.strip().splitlines()[-len(runs):]]


def compare_processes(baseline: Path, rounds: int, runs: list[Run]) -> dict[str, list[list[float]]]:
    """Main-thread CPU microseconds per step of each run, one fresh process per tree and round (baseline first)."""
    times: dict[str, list[list[float]]] = {"baseline": [[] for _ in runs], "this tree": [[] for _ in runs]}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(rounds):
            for name, tree in (("baseline", baseline), ("this tree", HERE)):
                for i, result in enumerate(measure(tree, runs, scratch)):
                    times[name][i].append(result["cpu_us"])
                    label = f" {' '.join(runs[i]['argv'])}" if len(runs) > 1 else ""
                    print(f"round {round_ + 1}: {name:9s} {result['cpu_us']:9.0f} us/step main-thread CPU "
                          f"({result['wall_us']:.0f} wall){label}", flush=True)
    return times


def table_runs(bench_args: list[str], seconds: float = 0.5) -> list[Run]:
    """The scaling table's shapes as benchmark arguments (``bench_args`` first, e.g. --threads)."""
    sys.path.insert(0, str(HERE / "benchmarks"))
    from scaling import shapes

    return [{"argv": bench_args + ["--M", str(s["M"]), "--N", str(s["N"]), "--replicas", str(s["replicas"]),
                                   "--dtype", s["dtype"]], "seconds": seconds} for s in shapes()]


def main(argv: list[str] | None = None) -> list[float]:
    """Compare the trees and print the speed-up of each run (the one of the flags, or the table's)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", type=Path, required=True, help="another checkout of this repository")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--table", action="store_true", help="every shape of the scaling table (scaling.py)")
    args, bench_args = parser.parse_known_args(argv)
    if not any((args.baseline / path).is_file() for path in ("benchmarks/bench.py", "tdlm_lightning/bench.py")):
        parser.error(f"--baseline {args.baseline}: no benchmarks/bench.py (or tdlm_lightning/bench.py) there")
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    runs = table_runs(bench_args) if args.table else [{"argv": bench_args, "seconds": 0}]
    times = compare_processes(args.baseline.resolve(), args.rounds, runs)
    ratios = []
    for i, run in enumerate(runs):
        base, new = (statistics.median(times[k][i]) for k in ("baseline", "this tree"))
        ratios.append(base / new)
        label = f" {' '.join(run['argv'])}" if len(runs) > 1 else ""
        print(f"median main-thread CPU per step: baseline {base:.0f} us, this tree {new:.0f} us: {base / new:.2f}x"
              f"{label}")
    return ratios


if __name__ == "__main__":
    main()
