"""Kill a real run (SIGKILL) or make one of its writes fail, and resume it: it must end bit for
bit identical.

Each run is a subprocess of `python train.py`, exactly as a user or SLURM would start it; a run
to be killed is a subprocess of `killed_run.py`, which kills itself at a chosen MD step. Failed
writes are injected in this process with monkeypatch.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import compose
from tdlm_lightning.run import build_run, execute

ROOT = Path(__file__).resolve().parents[1]
# t_w = 0.5 is MD step 50 of 150; checkpoints every 13 steps, so kills fall between them.
ARGS = ["data.n_train=20", "data.n_test=20", "machine.width=4", "machine.depth=4", "replicas.n_samples=2",
        "replicas.n_replicas=2", "replicas.t_w=0.5", "observe.t_w_auto=[0.2]", "t_max=1.5",
        "checkpoint.every_steps=13", "trainer.enable_progress_bar=false", "logger.tensorboard=false"]


def train(run_dir: Path, *extra: str, kill_at_step: int | None = None) -> subprocess.CompletedProcess:
    """`python train.py` in a subprocess, or `killed_run.py`, which dies at MD step `kill_at_step`."""
    if kill_at_step is None:
        command = [str(ROOT / "train.py"), *ARGS, *extra, f"hydra.run.dir={run_dir}"]
    else:
        command = [str(ROOT / "tests" / "killed_run.py"), str(run_dir), str(kill_at_step), *ARGS, *extra]
    return subprocess.run([sys.executable, *command], cwd=run_dir.parent, capture_output=True, text=True, timeout=300)


def fail_replace(monkeypatch: pytest.MonkeyPatch, name: str, nth: int) -> None:
    """Make the nth atomic replacement of a file called `name` fail halfway: the new content is
    cut to half its length, then the rename raises, as on a full disk or a lost mount."""
    real, seen = os.replace, 0

    def replace(src, dst, *args, **kwargs):
        nonlocal seen
        if Path(dst).name == name:
            seen += 1
            if seen == nth:
                os.truncate(src, os.path.getsize(src) // 2)
                raise OSError(f"injected failure of write {nth} of {name}")
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)


def assert_same_run(a: Path, b: Path) -> None:
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    x, y = np.load(a / "overlaps.npz"), np.load(b / "overlaps.npz")
    assert set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x)
    cx = torch.load(a / "checkpoints" / "last.ckpt", weights_only=False)
    cy = torch.load(b / "checkpoints" / "last.ckpt", weights_only=False)
    assert cx["tdlm"] == cy["tdlm"]
    for key, value in cx["state_dict"].items():
        assert torch.equal(value, cy["state_dict"][key]), key
    for p, q in zip(cx["optimizer_states"][0]["state"].values(), cy["optimizer_states"][0]["state"].values()):
        assert torch.equal(p["velocity"], q["velocity"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run per dtype, made on first use and shared by the module's tests."""
    runs: dict[str, Path] = {}

    def get(dtype: str) -> Path:
        if dtype not in runs:
            run_dir = tmp_path_factory.mktemp(f"reference_{dtype}") / "run"
            result = train(run_dir, f"machine.dtype={dtype}")
            assert result.returncode == 0, result.stderr[-2000:]
            runs[dtype] = run_dir
        return runs[dtype]

    return get


# float32: a kill before t_w, a resume through the spawn, a second kill after t_w, a resume to the
# end; float64: one kill after t_w.
KILLS = [("float32", [40, 112]), ("float64", [97])]


@pytest.mark.parametrize("dtype,kills", KILLS, ids=["f32_before_and_after_t_w", "f64_after_t_w"])
def test_killed_and_resumed_run_is_bit_identical(reference, tmp_path, dtype, kills):
    ref = reference(dtype)
    run_dir = tmp_path / "run"
    for step in kills:
        killed = train(run_dir, f"machine.dtype={dtype}", "ckpt_path=last", kill_at_step=step)
        assert killed.returncode == -9, killed.stderr[-2000:]
        saved = torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=False)["tdlm"]["md_step"]
        assert saved == (step // 13) * 13  # the last periodic checkpoint before the kill
    resumed = train(run_dir, f"machine.dtype={dtype}", "ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert_same_run(ref, run_dir)


def test_a_failed_write_keeps_the_previous_version_and_resume_completes(reference, tmp_path, monkeypatch):
    ref = reference("float32")
    run_dir = tmp_path / "run"
    with monkeypatch.context() as patch:
        fail_replace(patch, "metrics.csv", 25)
        with pytest.raises(OSError, match="injected failure of write 25 of metrics.csv"):
            execute(build_run(compose(ARGS + ["ckpt_path=last"]), run_dir))
    frame = pd.read_csv(run_dir / "metrics.csv")  # the 24th complete version, readable
    reference_rows = pd.read_csv(ref / "metrics.csv")
    assert len(frame) < len(reference_rows)
    pd.testing.assert_frame_equal(frame, reference_rows.iloc[: len(frame)])
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    before = checkpoint.read_bytes()
    with monkeypatch.context() as patch:
        fail_replace(patch, "last.ckpt", 1)
        with pytest.raises(OSError, match="injected failure of write 1 of last.ckpt"):
            execute(build_run(compose(ARGS + ["ckpt_path=last"]), run_dir))
    assert checkpoint.read_bytes() == before  # the checkpoint resumed from, intact
    assert not [p.name for p in run_dir.rglob("*.tmp")]  # no half-written file left behind
    resumed = train(run_dir, "ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert_same_run(ref, run_dir)


def test_resume_with_changed_physics_is_refused(reference, tmp_path):
    ref = reference("float32")
    result = train(tmp_path / "x", "machine.width=5",
                   f"ckpt_path={ref / 'checkpoints' / 'last.ckpt'}", "data.n_train=20")
    assert result.returncode != 0
    assert "width: checkpoint 4 vs config 5" in result.stderr


def test_sigterm_saves_a_checkpoint_stops_and_resumes(tmp_path):
    """SLURM pre-emption: SIGTERM -> checkpoint at the next MD step, non-zero exit, resumable."""
    import signal
    import time

    run_dir = tmp_path / "run"
    long = ["t_max=20", "checkpoint.every_steps=300"]
    process = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *ARGS, *long, f"hydra.run.dir={run_dir}"],
                               cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.time() + 120
    while not checkpoint.exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode != 0
    assert "RunInterrupted" in stderr and "ckpt_path=last" in stderr
    saved = torch.load(checkpoint, weights_only=False)["tdlm"]["md_step"]
    assert 300 <= saved < 2000
    resumed = train(run_dir, *long, "ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert torch.load(checkpoint, weights_only=False)["tdlm"]["md_step"] == 2000
    steps = pd.read_csv(run_dir / "metrics.csv").query("quantity == 'energy' and layer == 0").step
    assert steps.is_unique and steps.max() == 2000


def test_a_later_waiting_time_branches_from_the_checkpoint_before_an_earlier_spawn(reference, tmp_path):
    """Up to its spawn a run with t_w = 0.5 is the trajectory of any run with a later t_w, so
    a t_w = 0.8 run started from its before_t_w.ckpt ends identical to one run from t = 0."""
    branch_point = reference("float32") / "checkpoints" / "before_t_w.ckpt"
    meta = torch.load(branch_point, weights_only=False)["tdlm"]
    assert (meta["md_step"], meta["n_replicas"]) == (50, 1)
    scratch = train(tmp_path / "scratch", "replicas.t_w=0.8")
    branched = train(tmp_path / "branched", "replicas.t_w=0.8", f"ckpt_path={branch_point}")
    assert scratch.returncode == 0 and branched.returncode == 0, branched.stderr[-2000:]
    assert_same_run(tmp_path / "scratch", tmp_path / "branched")


def test_a_checkpoint_of_another_spin_layout_is_refused_before_loading():
    from tdlm_lightning.lightning.machine import ThermalMachine

    machine = ThermalMachine(width=3, depth=3, n_train=5, n_input=4)
    checkpoint = {"hyper_parameters": dict(machine.hparams), "tdlm": {"md_step": 7, "n_replicas": 1},
                  "state_dict": {"S": machine.S.detach().transpose(2, 3).clone()}}  # [L-1, R, M, N]
    with pytest.raises(ValueError, match=r"spins S have shape \[2, 1, 5, 3\].*\[2, 1, 3, 5\]"):
        machine.on_load_checkpoint(checkpoint)
