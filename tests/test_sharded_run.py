"""One run's replicas shared by two processes (trainer.devices=2, gloo on the CPU), against one process.

The two-process runs are `python train.py` subprocesses, as a user or SLURM starts them; Lightning
starts the second process. At kT = 0 the dynamics has no noise, so a trajectory depends only on
the initial state, which is the same slice of the same draw on any number of processes: two
processes must then give one process's observables bit for bit, also across a resume. (At
kT > 0 each process draws its own velocities and noise, so the trajectory depends on
trainer.devices; the noise streams' save and restore is checked rank by rank.)
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import TINY, compose
from tdlm_lightning.config import ConfigError
from tdlm_lightning.run import build_run, execute, prepare_config

ROOT = Path(__file__).resolve().parents[1]
# 4 samples: each process holds 2 of them and, after the spawn at t_w = 0.3 (MD step 30), their 4 replicas.
ARGS = ["data.n_train=20", "data.n_test=20", "machine.width=4", "machine.depth=4", "replicas.n_samples=4",
        "replicas.n_replicas=2", "replicas.t_w=0.3", "observe.t_w_auto=[0.1]", "t_max=0.6",
        "observe.points_per_decade=4", "checkpoint.every_steps=0", "trainer.enable_progress_bar=false",
        "logger.tensorboard=false"]
COLD = [*ARGS, "dynamics.temperature=0"]
TWO = "trainer.devices=2"


def launch(*args: str, cwd: Path) -> subprocess.Popen:
    """`python train.py args` in the background."""
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(process: subprocess.Popen) -> None:
    _, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr[-3000:]


def one_process(run_dir: Path, *args: str) -> Path:
    """The same run in this process (trainer.devices=1)."""
    execute(build_run(compose(list(args)), run_dir))
    return run_dir


def checkpoint(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=False)


def assert_same_state(a: dict, b: dict) -> None:
    """Positions, E(0) and velocities of two checkpoints, bit for bit."""
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    for p, q in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values()):
        assert torch.equal(p["velocity"], q["velocity"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """kT = 0 on two processes (started as a one-job sweep, -m) and on one, to t = 0.6; then both
    resumed from their last checkpoint (after the spawn) and extended to t = 0.8."""
    root = tmp_path_factory.mktemp("sharded")
    two = launch("-m", *COLD, TWO, f"hydra.sweep.dir={root / 'two'}", "hydra.sweep.subdir=job", cwd=root)
    one = one_process(root / "one", *COLD)
    finish(two)
    for name in ("one", "two/job"):
        shutil.copytree(root / name, root / f"{name}_extended")
    extend = [*COLD, "t_max=0.8", "ckpt_path=last"]
    two_extended = launch(*extend, TWO, f"hydra.run.dir={root / 'two/job_extended'}", cwd=root)
    one_process(root / "one_extended", *extend)
    finish(two_extended)
    return {"one": one, "two": root / "two/job", "one_extended": root / "one_extended",
            "two_extended": root / "two/job_extended"}


def assert_same_observables(one: Path, two: Path) -> None:
    """The tidy tables, the overlap matrices and the final state of two runs, bit for bit (T_kin to round-off)."""
    a, b = pd.read_csv(one / "metrics.csv"), pd.read_csv(two / "metrics.csv")
    kinetic = a.quantity == "kinetic_temperature"
    pd.testing.assert_frame_equal(a[~kinetic], b[~kinetic], check_exact=True)
    # T_kin sums v^2 over each process's block, then over the processes: float32 round-off of the sum.
    np.testing.assert_allclose(b[kinetic]["mean"], a[kinetic]["mean"], rtol=1e-6)
    assert {"c", "C", "q", "Q", "q_test", "energy", "S2"} <= set(b.quantity)
    x, y = np.load(one / "overlaps.npz"), np.load(two / "overlaps.npz")
    assert set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x)
    assert y["q"].shape[-2:] == (8, 8)  # pairs of replicas held by different processes included
    assert_same_state(checkpoint(one), checkpoint(two))


def test_two_processes_give_the_observables_of_one_bit_for_bit(runs):
    assert_same_observables(runs["one"], runs["two"])
    assert (checkpoint(runs["one"])["trainer_devices"], checkpoint(runs["two"])["trainer_devices"]) == (1, 2)
    # Rank 0 alone writes: the run directory has what one process writes, and no more.
    written = {p.relative_to(runs["two"]) for p in runs["two"].rglob("*") if ".hydra" not in p.parts}
    assert written - {Path("train.log")} == {p.relative_to(runs["one"]) for p in runs["one"].rglob("*")}


def test_a_sharded_run_resumed_after_the_spawn_continues_as_one_process(runs):
    assert checkpoint(runs["two_extended"])["tdlm"]["md_step"] == 80
    assert_same_observables(runs["one_extended"], runs["two_extended"])
    # Each rank took back its own generator and noise stream (kT = 0 draws no noise, so they are as saved).
    before, after = (checkpoint(runs[k])["optimizer_states"][0] for k in ("two", "two_extended"))
    assert before["noise_stream"] == after["noise_stream"]
    assert all(torch.equal(g, h) for g, h in zip(before["generator"], after["generator"]))
    keys = [stream["key"] for stream in after["noise_stream"]]
    assert len(keys) == 2 and keys[0] != keys[1]  # each process's replicas have noise of their own


def test_resume_with_another_number_of_processes_is_refused(runs, tmp_path):
    saved = runs["two"] / "checkpoints" / "last.ckpt"
    with pytest.raises(ValueError, match="trainer.devices=2 and this run has trainer.devices=1"):
        one_process(tmp_path / "run", *COLD, f"ckpt_path={saved}")


def test_devices_must_divide_the_samples():
    with pytest.raises(ConfigError, match="trainer.devices.*must divide replicas.n_samples=3") as error:
        prepare_config(compose([*TINY, "replicas.n_samples=3", TWO]))
    assert error.value.key == "trainer.devices"
