"""How an MD step's threads are shared between torch, the compiled kernels and the noise, side by side.

    python benchmarks/thread_policy.py [--M 2000 --N 10 --L 10 --replicas 8] [--rounds 8] [--steps 20]

Times `ThermalMachine.integrate` at the benchmark's config under five arrangements, interleaved
round by round (best of ``--rounds`` blocks of ``--steps`` steps, so that load on the machine
from elsewhere hits them alike):
  policy       the default (`machine.cores_for_the_step`, `ThermalMachine.make_optimizer`): where the
               compiled kernels carry the step, no noise worker (the fused step makes the noise on
               the kernels' threads), torch on one thread, the kernels on all;
  worker       the noise drawn ahead on a worker thread, with the same thread counts;
  torch on all no worker, torch's intra-op threads left as they are beside the kernels';
  shared       the worker, and torch's threads left as they are;
  one thread   no worker, everything on one thread.
Prints each time and its ratio to the policy's. The arrangement changes no number of the
trajectory (tests/test_performance_paths.py).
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
    policy = machine.cores_for_the_step

    def as_they_are(optimizer, kernels_carry_the_step):
        return contextlib.nullcontext()

    arrangements = {"policy": (cores, None, policy), "worker": (cores, True, policy),
                    "torch on all": (cores, None, as_they_are), "shared": (cores, True, as_they_are),
                    "one thread": (1, None, policy)}
    runs = {}
    for name, (threads, prefetch, context) in arrangements.items():
        tdlm = bench.make_machine(setup)
        runs[name] = (tdlm, tdlm.make_optimizer(prefetch_noise=prefetch), threads, context)
    best = dict.fromkeys(runs, float("inf"))
    try:
        for round_ in range(args.rounds + 1):  # round 0 warms up
            for name, (tdlm, optimizer, threads, context) in runs.items():
                torch.set_num_threads(threads)
                machine.cores_for_the_step = context
                start = time.perf_counter()
                tdlm.integrate(args.steps, optimizer)
                seconds = (time.perf_counter() - start) / args.steps
                if round_:
                    best[name] = min(best[name], seconds)
    finally:
        machine.cores_for_the_step = policy
        torch.set_num_threads(cores)
    print(f"M={args.M} N={args.N} L={args.L} replicas={args.replicas}, {cores} threads; best of {args.rounds} "
          f"blocks of {args.steps} steps")
    for name, (tdlm, optimizer, _, _) in runs.items():
        print(f"  {name:12s} {best[name] * 1e3:7.2f} ms/step  {best[name] / best['policy']:5.2f}x the policy's"
              f"  (noise {optimizer.noise_path})")


if __name__ == "__main__":
    main()
