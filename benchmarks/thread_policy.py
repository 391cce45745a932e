"""How an MD step's threads are shared with the noise worker, side by side.

    python benchmarks/thread_policy.py [--M 2000 --N 10 --L 10 --replicas 8] [--rounds 8] [--steps 20]

Times `ThermalMachine.integrate` at the benchmark's config under four arrangements, interleaved
round by round (best of ``--rounds`` blocks of ``--steps`` steps, so that load on the machine
from elsewhere hits them alike):
  policy      the default: noise drawn ahead on a worker thread, torch one thread less, the compiled
              kernels on all threads (`machine.cores_beside_noise`);
  shared      the worker beside torch's and the kernels' full thread count;
  one thread  the worker, everything else on one thread;
  no worker   the fused step makes the noise itself, on all threads (no noise buffer).
Prints each time and its ratio to the policy's.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from tdlm_lightning import bench, machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for key, default in (("M", 2000), ("N", 10), ("L", 10), ("replicas", 8), ("rounds", 8), ("steps", 20)):
        parser.add_argument(f"--{key}", type=int, default=default)
    args = parser.parse_args()
    if min(args.M, args.N, args.replicas, args.rounds, args.steps) < 1 or args.L < 2:
        parser.error("sizes, --rounds and --steps must be >= 1 (and --L >= 2)")
    cores = torch.get_num_threads()
    setup = bench.parse_args(["--M", str(args.M), "--N", str(args.N), "--L", str(args.L),
                              "--replicas", str(args.replicas)])
    torch.manual_seed(0)
    policy = machine.cores_beside_noise
    arrangements = {"policy": (cores, True, policy), "shared": (cores, True, lambda _: contextlib.nullcontext()),
                    "one thread": (1, True, policy), "no worker": (cores, False, policy)}
    runs = {}
    for name, (threads, prefetch, context) in arrangements.items():
        tdlm = bench.make_machine(setup)
        optimizer = tdlm.make_optimizer(prefetch_noise=prefetch)
        runs[name] = (tdlm, optimizer, threads, context)
    best = dict.fromkeys(runs, float("inf"))
    try:
        for round_ in range(args.rounds + 1):  # round 0 warms up
            for name, (tdlm, optimizer, threads, context) in runs.items():
                torch.set_num_threads(threads)
                machine.cores_beside_noise = context
                start = time.perf_counter()
                tdlm.integrate(args.steps, optimizer)
                seconds = (time.perf_counter() - start) / args.steps
                if round_:
                    best[name] = min(best[name], seconds)
    finally:
        machine.cores_beside_noise = policy
        torch.set_num_threads(cores)
    print(f"M={args.M} N={args.N} L={args.L} replicas={args.replicas}, {cores} threads; best of {args.rounds} "
          f"blocks of {args.steps} steps")
    for name, seconds in best.items():
        print(f"  {name:11s} {seconds * 1e3:7.2f} ms/step  {seconds / best['policy']:5.2f}x the policy's")


if __name__ == "__main__":
    main()
