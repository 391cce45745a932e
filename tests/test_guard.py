"""The divergence guard stops bad physics with a message naming step, layer and cause."""

from __future__ import annotations

import math

import pytest
import torch

from tdlm_lightning.simulation.reporters.guard import DivergenceError
from tdlm_lightning.run import build_run, execute


def test_too_large_dt_stops_the_run_and_keeps_the_last_good_checkpoint(tiny_config, tmp_path):
    # dt = 2 makes the half-drifts cross the whole box in a step; the kinetic temperature
    # explodes past the bound set by the initial energy.
    run = build_run(tiny_config("dynamics.dt=2.0", "t_max=400", "checkpoint.every_steps=2"), tmp_path / "run")
    with pytest.raises(DivergenceError, match=r"MD step \d+: kinetic temperature .* hottest layer [SJ]_\d+ .*dt too"):
        execute(run)
    saved = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert saved["tdlm"]["md_step"] < run.simulation.md_step  # the bad step was never checkpointed


def test_non_finite_state_names_the_layer(tiny_config, tmp_path):
    run = build_run(tiny_config(), tmp_path / "run")
    with torch.no_grad():
        run.simulation.state.S[1, 0, 0, 0] = math.nan  # hidden layer S_2
    # Checked before the first step too: S_2 enters E_2 (as S_2) and E_3 (through J_3 S_2) only.
    with pytest.raises(DivergenceError, match="MD step 0: energies not finite in layers E_2, E_3 "):
        execute(run)


def test_window_tolerates_a_short_excursion(tiny_config, tmp_path):
    run = build_run(tiny_config("guard.kinetic_temperature_max=1e-12", "guard.window=100"), tmp_path / "run")
    execute(run)  # out of band for the whole (short) run, but never for a full window
    assert run.simulation.md_step == run.simulation.total_steps
