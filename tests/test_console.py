"""What a run prints: no third-party noise, and a short table at the end instead of the summary."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tdlm_lightning.console import summary_table

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = {"md_steps": 300, "time": 3.0, "wall_seconds": 12.34, "steps_per_second": 24.31,
           "energy_ratio_final": 0.012344, "energy_ratio_final_sem": 0.00123, "test_accuracy_sign_final": 0.5,
           "test_accuracy_sign_final_sem": 0.25, "test_accuracy_tanh_final": math.nan,
           "q_star": {1: 0.31371, 2: 0.0004}, "q_star_normalised": {1: 0.99999, 2: 0.0123},
           "s2_star": {1: 0.31372, 2: 0.1}, "phase": {1: "solid", 2: "collapsed"}, "relaxation": []}


def test_the_table_lists_the_finals_and_each_layer_then_the_run_directory():
    lines = summary_table(SUMMARY, "/runs/x").splitlines()
    assert lines[0] == "finished 300 MD steps (t = 3) in 12.3 s, 24.3 steps/s"
    assert lines[1].split() == ["E/E0", "0.01234", "±", "0.0012"]
    assert lines[2].split() == ["A_sign", "0.5", "±", "0.25"]
    assert lines[3].split() == ["A_tanh", "-"]  # not measured
    assert lines[5].split() == ["1", "0.3137", "1.0000", "0.3137", "solid"]
    assert lines[6].split() == ["2", "0.0004", "0.0123", "0.1000", "collapsed"]
    assert lines[-1] == "outputs in /runs/x (run.json holds the full summary)"
    no_replicas = {k: v for k, v in SUMMARY.items() if k not in ("q_star", "q_star_normalised", "s2_star", "phase")}
    assert len(summary_table(no_replicas, "/runs/x").splitlines()) == 5


@pytest.mark.slow
def test_a_run_prints_no_third_party_tips_or_warnings_and_ends_with_the_table(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "experiment=smoke", f"hydra.run.dir={tmp_path}"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    console = result.stdout + result.stderr
    for noise in ("Tip:", "litlogger", "LeafSpec", "deprecated", "CUDA_HOME"):
        assert noise not in console, noise
    lines = result.stdout.strip().splitlines()  # the run's log; Lightning's lines go to stderr
    assert lines[-1] == f"outputs in {tmp_path} (run.json holds the full summary)"
    layers = pd.read_csv(tmp_path / "layers.csv")  # the profile as the run wrote it
    expected = [[str(row.layer), f"{row.q_star:.4f}", f"{row.q_star_normalised:.4f}", f"{row.s2_star:.4f}", row.phase]
                for row in layers.itertuples()]
    assert [line.split() for line in lines[-1 - len(layers):-1]] == expected
    assert len(console) < 2000
