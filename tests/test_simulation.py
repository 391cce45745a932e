"""A TDLM run and measured in a plain Python loop: `Simulation` and its reporters, without Lightning."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from simulations import small_simulation
from tdlm_lightning.simulation.reporters.recorder import RunRecorder
from tdlm_lightning.simulation.reporters.training_monitor import TrainingMonitor

TESTS = Path(__file__).resolve().parent

PLAIN_LOOP = """
import json, sys
from simulations import small_simulation
from tdlm_lightning.simulation.reporters.correlations import CorrelationMonitor
from tdlm_lightning.simulation.reporters.recorder import RunRecorder

simulation = small_simulation(n_train=12, width=3, depth=3, n_samples=2, dtype="float64", dt=1e-2, temperature=1e-3,
                              friction=1.0, t_max=0.5, backend="torch")
t_w = 20
recorder = RunRecorder(sys.argv[1])
monitor = CorrelationMonitor(recorder, simulation.total_steps, 4, {0.2: t_w}, spawn_t_w=0.2)
simulation.run_to(t_w)
simulation.spawn_replicas(3)
simulation.run_to(reporters=[monitor, recorder])
S = simulation.state.S
q = simulation.view.state.S.new_zeros(S.shape[0])
for sample in range(2):  # q_l: the mean over pairs a < b of one sample's replicas of S^a . S^b / (N M)
    replicas = S[:, 3 * sample:3 * sample + 3].flatten(2)
    pairs = [(a, b) for a in range(3) for b in range(a + 1, 3)]
    q += sum((replicas[:, a] * replicas[:, b]).mean(dim=1) for a, b in pairs) / len(pairs) / 2
frame = recorder.table.frame()
rows = frame[(frame.quantity == "q") & (frame.layer > 0)]
print(json.dumps({"lightning": "lightning" in sys.modules, "step": simulation.md_step,
                  "measured_at": sorted(set(rows.step)), "last": rows[rows.step == simulation.md_step]["mean"].tolist(),
                  "direct": q.tolist(), "first": rows[rows.t == 0]["mean"].tolist(),
                  "s2_at_t_w": [float(s) for s in monitor.snapshots[0.2][0].square().mean(dim=(1, 2, 3))]}))
"""


def test_a_plain_loop_runs_to_t_w_spawns_replicas_and_measures_q_without_lightning(tmp_path):
    """In a fresh interpreter: the run imports no Lightning, q_l is measured on the reporter's clock
    from t_w on, equals S_l^a . S_l^b / (N M) over the pairs of a sample computed from the final
    state, and at t = 0 after the spawn equals <S_l^2> (the replicas are copies of their sample).
    The state is float64 and the table keeps its pair means in float32: they agree to float32's
    rounding, 6e-8 relative (tolerance 2e-7)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(TESTS.parent)]), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", PLAIN_LOOP, str(tmp_path)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert not out["lightning"]
    assert out["step"] == 50 and out["measured_at"][0] == 20 and out["measured_at"][-1] == 50
    assert out["last"] == pytest.approx(out["direct"], rel=2e-7)
    assert out["first"] == pytest.approx(out["s2_at_t_w"], rel=2e-7)
    assert (tmp_path / "metrics.csv").is_file()


def test_a_state_dict_continues_the_same_trajectory_bit_for_bit(tmp_path):
    """Stopped at step 15 and continued from `state_dict()` in a new simulation (after the spawn, on
    the philox stream and a cooling schedule), the run ends where the uninterrupted one does."""
    settings = dict(n_train=12, width=3, depth=4, temperature=1e-4, t_max=0.4,
                    schedule={"kind": "linear", "T_start": 1e-2, "T_end": 1e-4, "start": 0, "end": 30})

    def started():
        simulation = small_simulation(**settings)
        torch.manual_seed(7)  # the optimizer's generator is seeded from the global one
        simulation.make_optimizer()
        simulation.run_to(10)
        simulation.spawn_replicas(2)
        return simulation

    whole = started()
    whole.run_to(40)
    stopped = started()
    stopped.run_to(15)
    saved = stopped.state_dict()
    resumed = small_simulation(**settings)
    resumed.load_state_dict(saved)
    assert (resumed.md_step, resumed.n_replicas, resumed.bath_temperature()) == (15, 2, stopped.bath_temperature())
    resumed.run_to(40)
    for a, b in zip([*whole.state, *whole.velocities()], [*resumed.state, *resumed.velocities()]):
        assert torch.equal(a, b)
    assert torch.equal(whole.view.initial_energy, resumed.view.initial_energy)


def test_e0_is_taken_once_at_t_0_and_reading_the_ratio_changes_nothing(tmp_path):
    simulation = small_simulation(temperature=1e-3, t_max=0.2, backend="torch")
    assert torch.isnan(simulation.energy_ratio()).all()  # no E(0) before the run starts
    assert torch.isnan(simulation.view.initial_energy).all()
    recorder = RunRecorder(tmp_path)
    simulation.run_to(reporters=[TrainingMonitor(recorder, simulation.total_steps, 4), recorder])
    frame = recorder.table.frame()
    ratio = frame[(frame.quantity == "energy_ratio") & (frame.layer == 0)].sort_values("step")
    assert ratio["mean"].iloc[0] == 1.0 and ratio.step.iloc[0] == 0  # E(0) / E(0)
    e0 = simulation.view.initial_energy.clone()
    simulation.run_to(30)  # a later run from here takes no new E(0)
    assert torch.equal(simulation.view.initial_energy, e0)


def test_an_interrupt_ends_run_to_at_the_next_stop_and_the_next_call_goes_on():
    simulation = small_simulation(temperature=1e-3, t_max=0.3, backend="torch")

    class InterruptAt:
        def next_step(self, step: int) -> int | None:
            return 10 if step < 10 else None

        def report(self, view) -> None:
            if view.step == 10:
                simulation.interrupt()  # as a signal handler would, mid-run

    simulation.run_to(reporters=[InterruptAt()])
    assert simulation.md_step == 10
    simulation.run_to()
    assert simulation.md_step == simulation.total_steps == 30
