"""Time `integrate` in this tree and in another checkout, alternating, and print the ratio.

    git worktree add /tmp/base <commit>
    python benchmarks/compare_trees.py --baseline /tmp/base [--rounds 4] [--M 200 --replicas 2 --steps 600]

Each round runs one fresh process per tree (baseline first), which builds the benchmark's
machine (`make_machine` of the tree's benchmark, seed 0), integrates 20 warm-up steps and then
`--steps` steps three times, and reports the best wall and main-thread CPU time per step.
The CPU time leaves out the time a shared virtual machine loses its CPU to others, so it is
the number to compare; the medians over rounds give the speed-up. The processes run from a
scratch directory with the tree first on PYTHONPATH, so each really imports its own package.
The benchmark module is ``benchmarks/bench.py`` (or, in older trees, ``tdlm_lightning/bench.py``).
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

HERE = Path(__file__).resolve().parents[1]
MEASURE = """
import json, os, sys, time, torch
sys.path.append(os.path.join(os.environ["PYTHONPATH"], "benchmarks"))
try:
    from bench import make_machine, parse_args
except ImportError:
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


def main(argv: list[str] | None = None) -> float:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", type=Path, required=True, help="another checkout of this repository")
    parser.add_argument("--rounds", type=int, default=4)
    args, bench_args = parser.parse_known_args(argv)
    if not any((args.baseline / path).is_file() for path in ("benchmarks/bench.py", "tdlm_lightning/bench.py")):
        parser.error(f"--baseline {args.baseline}: no benchmarks/bench.py (or tdlm_lightning/bench.py) there")
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    times = compare_processes(args.baseline.resolve(), args.rounds, bench_args)
    base, new = (statistics.median(times[k]) for k in ("baseline", "this tree"))
    print(f"median main-thread CPU per step: baseline {base:.0f} us, this tree {new:.0f} us: {base / new:.2f}x")
    return base / new


if __name__ == "__main__":
    main()
