"""What the resume and fault tests compare: two runs' outputs, and a run directory's files at an instant."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
# t_w = 0.5 is MD step 50 of 150; checkpoints every 13 steps, so kills fall between them.
ARGS = ["data.n_train=20", "data.n_test=20", "machine.width=4", "machine.depth=4", "replicas.n_samples=2",
        "replicas.n_replicas=2", "replicas.t_w=0.5", "observe.t_w_auto=[0.2]", "t_max=1.5",
        "checkpoint.every_steps=13", "trainer.enable_progress_bar=false", "logger.tensorboard=false"]
ENV = {"OMP_NUM_THREADS": "1"}


def train(run_dir: Path, *extra: str, fault: str | None = None) -> subprocess.CompletedProcess:
    """`python train.py` in a subprocess, or `killed_run.py` meeting `fault` (see that script)."""
    if fault is None:
        command = [str(ROOT / "train.py"), *ARGS, *extra, f"hydra.run.dir={run_dir}"]
    else:
        command = [str(ROOT / "tests" / "killed_run.py"), str(run_dir), fault, *ARGS, *extra]
    return subprocess.run([sys.executable, *command], cwd=run_dir.parent, capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, **ENV})


def assert_same_run(a: Path, b: Path) -> None:
    """The same trajectory and measurements: tidy table, overlaps, layer table, relaxation times, the
    final state and velocities."""
    for name in ("metrics.csv", "layers.csv", "relaxation.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    x, y = np.load(a / "overlaps.npz"), np.load(b / "overlaps.npz")
    assert set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x)
    cx = torch.load(a / "checkpoints" / "last.ckpt", weights_only=False)
    cy = torch.load(b / "checkpoints" / "last.ckpt", weights_only=False)
    assert cx["tdlm"] == cy["tdlm"]
    for key, value in cx["state_dict"].items():
        assert torch.equal(value, cy["state_dict"][key]), key
    for p, q in zip(cx["optimizer_states"][0]["state"].values(), cy["optimizer_states"][0]["state"].values()):
        assert torch.equal(p["velocity"], q["velocity"])


def snapshot(run_dir: Path) -> dict[str, bytes]:
    """Every file below run_dir and its bytes."""
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


def leftovers(run_dir: Path) -> list[str]:
    return [p.name for p in run_dir.rglob("*.tmp")]
