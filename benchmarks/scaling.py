"""How the cost of an MD step grows with the shape: ``python benchmarks/bench.py --scaling``.

From the benchmark shape (M = 2000, N = 10, L = 10, 8 replicas) one axis at a time: M = 200 ..
2000 images, width N = 10 .. 100, 2 .. 32 replicas, each in float32 and float64. Each row is
`Simulation.advance` (path (b) of the benchmark): MD steps/s,
replica-steps/s, the time per replica-step and per degree of freedom, and the memory the MD
loop holds per replica. A job's time is about its MD steps over the steps/s of its shape (the
cost per degree of freedom and replica is nearly flat past a few hundred images; N enters
squared through the hidden layers' products). ``--figure PATH`` draws the table.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BASE = {"M": 2000, "N": 10, "replicas": 8}
AXES = {"M": (200, 500, 1000, 2000), "N": (10, 20, 50, 100), "replicas": (2, 4, 8, 16, 32)}
DTYPES = ("float32", "float64")
MIN_SECONDS, MIN_STEPS = 1.0, 3  # timed per shape: at least this long and this many steps


@dataclass(frozen=True)
class Row:
    """One shape's measured cost."""

    M: int
    N: int
    replicas: int
    dtype: str
    dof: int              # degrees of freedom per replica
    steps_per_s: float
    mb_per_replica: float  # memory held by the MD loop

    @property
    def us_per_replica_step(self) -> float:
        return 1e6 / (self.steps_per_s * self.replicas)

    @property
    def ns_per_dof(self) -> float:
        return 1e9 / (self.steps_per_s * self.replicas * self.dof)


def shapes() -> list[dict[str, Any]]:
    """The table's shapes: the base shape, then each axis varied alone, every shape in both dtypes."""
    out: list[dict[str, int]] = []
    for axis, values in AXES.items():
        for value in values:
            shape = {**BASE, axis: value}
            if shape not in out:
                out.append(shape)
    return [{**shape, "dtype": dtype} for shape in out for dtype in DTYPES]


def measure(args: argparse.Namespace, shape: dict[str, Any]) -> Row:
    """Steps/s and memory of one shape (the benchmark's machine, seed 0), timed for MIN_SECONDS."""
    import torch

    from bench import held_memory, make_simulation

    torch.manual_seed(0)
    machine = make_simulation(argparse.Namespace(**{**vars(args), **shape}))
    machine.make_optimizer()
    machine.advance(2)  # warm-up
    clock = time.thread_time if torch.get_num_threads() == 1 else time.perf_counter  # one thread: its CPU time
    steps, start = 0, clock()
    while steps < MIN_STEPS or clock() - start < MIN_SECONDS:
        machine.advance(1)
        steps += 1
    seconds = (clock() - start) / steps
    R = machine.n_total
    dof = sum(t.numel() for t in machine.state) // R
    held = sum(held_memory(machine).values())
    return Row(shape["M"], shape["N"], R, shape["dtype"], dof, 1 / seconds, held / R / 1e6)


HEADER = (f"{'M':>5s} {'N':>4s} {'R':>3s} {'dtype':8s} {'dof/replica':>11s} {'steps/s':>9s} {'replica-steps/s':>15s} "
          f"{'us/replica-step':>15s} {'ns/dof':>7s} {'MB/replica':>10s}")


def line(r: Row) -> str:
    """One row of the table, aligned with HEADER."""
    return (f"{r.M:5d} {r.N:4d} {r.replicas:3d} {r.dtype:8s} {r.dof:11d} {r.steps_per_s:9.1f} "
            f"{r.steps_per_s * r.replicas:15.1f} {r.us_per_replica_step:15.1f} {r.ns_per_dof:7.2f} "
            f"{r.mb_per_replica:10.3f}")


def draw(rows: list[Row], path: Path, title: str) -> None:
    """Time per replica-step against each axis (the others at the base shape), both dtypes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4 * len(AXES), 3.6))
    axes = fig.subplots(1, len(AXES), sharey=True)
    for ax, (axis, values) in zip(axes, AXES.items()):
        for dtype, marker in zip(DTYPES, "os"):
            along = sorted((r for r in rows if r.dtype == dtype
                            and all(getattr(r, k) == v for k, v in BASE.items() if k != axis)),
                           key=lambda r: getattr(r, axis))
            ax.plot([getattr(r, axis) for r in along], [r.us_per_replica_step for r in along], marker=marker,
                    label=dtype)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(values, [str(v) for v in values])
        ax.set_xticks([], minor=True)  # the log axis' minor labels would overlap the values'
        ax.set_xlabel({"M": "images M", "N": "width N", "replicas": "replicas"}[axis])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("us per replica-step")
    axes[0].legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(args: argparse.Namespace, figure: Path | None, title: str) -> list[Row]:
    """Measure every shape, print the table and draw it when asked."""
    print(HEADER)
    rows = []
    for shape in shapes():
        rows.append(measure(args, shape))
        print(line(rows[-1]), flush=True)
    if figure is not None:
        draw(rows, figure, title)
        print(f"figure: {figure}")
    return rows

