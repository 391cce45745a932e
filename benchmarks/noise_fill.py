"""The philox noise stream's compiled fill against torch's `normal_`, side by side.

    python benchmarks/noise_fill.py [--sizes 53320 1508800] [--repeats 5] [--reference]

For each size (defaults: one step's noise at the default run's shape and at the issue's
benchmark config), times filling a float32 buffer with `philox.fill_` (the compiled fill) and
with `Tensor.normal_` (mt19937 + Box-Muller), alternating, best of ``--repeats``, one thread,
and prints both and their ratio. ``--reference`` also times the stream's torch version (what
runs without a compiler).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from tdlm_lightning.optim import philox


def best_seconds(run: Callable[[int], object], repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``run(i)``."""
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        run(i)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[53_320, 1_508_800])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--reference", action="store_true", help="also time the stream's torch version")
    args = parser.parse_args()
    if min(args.sizes) < 1 or args.repeats < 1:
        parser.error(f"--sizes and --repeats must be >= 1, got {args.sizes} and {args.repeats}")
    kernel = philox.verified_philox()
    if kernel is None:
        raise SystemExit(f"no compiled philox fill here: {philox.native.problem(philox.SOURCE) or 'TDLM_NATIVE=0'}")
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(0)
    for n in args.sizes:
        out = torch.empty(n)
        fill = best_seconds(lambda i: kernel(out, 0, i, (1, 2), 1.0), args.repeats)
        normal = best_seconds(lambda i: out.normal_(generator=generator), args.repeats)
        line = (f"{n:>9} values: philox fill {fill * 1e6:8.0f} us, normal_ {normal * 1e6:8.0f} us, "
                f"normal_ / fill = {normal / fill:.2f}x")
        if args.reference:
            reference = best_seconds(lambda i: philox.philox_normal_reference(n, 0, i, (1, 2)), args.repeats)
            line += f"; torch version {reference * 1e6:.0f} us = {reference / normal:.1f}x normal_"
        print(line)


if __name__ == "__main__":
    main()
