"""Kill a real float64 run (SIGKILL) and resume it: it must end bit for bit identical; a resume
with other settings is refused in one line; a later t_w branches from before_t_w.ckpt.

A run to be killed is a subprocess of `killed_run.py`, which kills itself at a chosen MD step;
the refused resume is `python train.py`, as a user or SLURM starts it. The float32 kills, the
signals, full disks, damaged checkpoints and second writers are the fault-injection suite's
(tests/test_faults.py).
"""

from __future__ import annotations

import pytest
import torch

from conftest import compose
from run_outputs import ARGS, assert_same_run, snapshot, train
from simulations import small_simulation
from tdlm_lightning.run import build_run, execute

F64 = "machine.dtype=float64"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted float64 run, as train.py makes it."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    result = train(run_dir, F64)
    assert result.returncode == 0, result.stderr[-2000:]
    return run_dir


def test_a_killed_float64_run_resumes_bit_for_bit(reference, tmp_path):
    run_dir = tmp_path / "run"
    killed = train(run_dir, F64, "ckpt_path=last", fault="kill@97")
    assert killed.returncode == -9, killed.stderr[-2000:]
    saved = torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=False)["tdlm"]["md_step"]
    assert saved == (97 // 13) * 13  # the last periodic checkpoint before the kill
    resumed = train(run_dir, F64, "ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert_same_run(reference, run_dir)


def test_resume_with_changed_physics_is_refused_in_one_line_before_anything_is_written(reference, tmp_path):
    checkpoint = reference / "checkpoints" / "last.ckpt"
    run_dir = tmp_path / "other"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("quantity\n")
    result = train(run_dir, F64, "machine.width=5", f"ckpt_path={checkpoint}")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: checkpoint {checkpoint}: the checkpoint was made with other settings (width: checkpoint 4 vs config "
        "5); only t_max and the backend may change when resuming; give the overrides it was made with (its run's "
        ".hydra/overrides.yaml), or start afresh in another hydra.run.dir")
    assert (run_dir / "metrics.csv").read_text() == "quantity\n" and not (run_dir / "run.json").exists()


def test_a_later_waiting_time_branches_from_the_checkpoint_before_an_earlier_spawn(reference, tmp_path):
    """Up to its spawn a run with t_w = 0.5 is the trajectory of any run with a later t_w, so
    a t_w = 0.8 run started from its before_t_w.ckpt ends identical to one run from t = 0."""
    branch_point = reference / "checkpoints" / "before_t_w.ckpt"
    meta = torch.load(branch_point, weights_only=False)["tdlm"]
    assert (meta["md_step"], meta["n_replicas"]) == (50, 1)
    for name, extra in (("scratch", []), ("branched", [f"ckpt_path={branch_point}"])):
        execute(build_run(compose(ARGS + [F64, "replicas.t_w=0.8", *extra]), tmp_path / name))
    assert_same_run(tmp_path / "scratch", tmp_path / "branched")
    assert "checkpoints/previous.ckpt" in snapshot(tmp_path / "branched")  # the checkpoint before the last, kept


def test_a_checkpoint_of_another_spin_layout_is_refused_before_loading():
    from tdlm_lightning.lightning.machine import ThermalMachine

    machine = ThermalMachine(small_simulation(n_train=5, width=3, depth=3, n_samples=1, n_input=4))
    checkpoint = {"hyper_parameters": dict(machine.hparams), "tdlm": {"md_step": 7, "n_replicas": 1},
                  "state_dict": {"S": machine.simulation.state.S.detach().transpose(2, 3).clone()}}  # [L-1, R, M, N]
    with pytest.raises(ValueError, match=r"spins S have shape \[2, 1, 5, 3\].*\[2, 1, 3, 5\]"):
        machine.on_load_checkpoint(checkpoint)
