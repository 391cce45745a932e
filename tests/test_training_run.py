"""Real (tiny) training runs through the same builder train.py uses."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from tdlm_lightning.run import build_run, execute
from tdlm_lightning.md.clock import log_spaced_steps


def run_tiny(cfg, tmp_path, name="run"):
    run = build_run(cfg, tmp_path / name)
    summary = execute(run)
    return run, summary, pd.read_csv(tmp_path / name / "metrics.csv")


def test_md_step_count_is_exact_and_logged(tiny_config, tmp_path):
    cfg = tiny_config("t_max=0.37", "dynamics.dt=0.01")
    run, summary, frame = run_tiny(cfg, tmp_path)
    assert run.simulation.md_step == 37 == summary["md_steps"]
    energy_steps = sorted(frame[(frame.quantity == "energy") & (frame.layer == 0)].step)
    assert energy_steps == log_spaced_steps(37, 4)
    times = frame[frame.quantity == "time"]
    np.testing.assert_allclose(times["mean"], times.step * 0.01)
    # trainer.global_step counts integration chunks: one per measurement interval.
    assert run.trainer.global_step == len(energy_steps) - 1


def test_same_seed_same_trajectory_different_seed_differs(tiny_config, tmp_path):
    first, _, f1 = run_tiny(tiny_config("seed=3"), tmp_path, "a")
    second, _, f2 = run_tiny(tiny_config("seed=3"), tmp_path, "b")
    third, _, f3 = run_tiny(tiny_config("seed=4"), tmp_path, "c")
    for p, q in zip(first.simulation.state, second.simulation.state):
        assert torch.equal(p, q)
    pd.testing.assert_frame_equal(f1, f2)
    assert not torch.equal(first.simulation.state.J_in, third.simulation.state.J_in)


def network_accuracy(weights: list[np.ndarray], images: np.ndarray, labels: np.ndarray, activation: str) -> float:
    """Appendix D's test network image by image in float64 numpy: the share of images whose
    argmax class is the label's, averaged over the replicas (one per sample here)."""
    shares = []
    for r in range(weights[0].shape[0]):
        hits = 0
        for image, label in zip(images, labels):
            x = image
            for J in weights[:-1]:
                field = J[r] @ x
                x = np.where(field >= 0, 1.0, -1.0) if activation == "sign" else np.tanh(field)
            hits += int(np.argmax(weights[-1][r] @ x) == np.argmax(label))
        shares.append(hits / len(images))
    return float(np.mean(shares))


def test_energy_falls_and_the_final_accuracies_are_the_final_weights(tiny_config, tmp_path):
    run, summary, frame = run_tiny(tiny_config("t_max=5.0"), tmp_path)
    ratio = frame[(frame.quantity == "energy_ratio") & (frame.layer == 0)].sort_values("step")["mean"].to_numpy()
    assert ratio[0] == pytest.approx(1.0)
    assert np.isfinite(ratio).all() and ratio[-1] < 0.9
    weights = [J.detach().double().numpy() for J in run.simulation.state.weight_layers()]
    data = run.datamodule.data
    for split, images, labels in (("test", data.test_images, data.test_labels),
                                  ("train", data.train_images, data.train_labels)):
        for activation in ("sign", "tanh"):
            expected = network_accuracy(weights, images.double().numpy(), labels.numpy(), activation)
            # float64 fields of the float32 weights: a sign flips only for a field within round-off of 0
            assert summary[f"{split}_accuracy_{activation}_final"] == pytest.approx(expected, abs=1e-6), (split,
                                                                                                          activation)


def test_run_json_records_the_backend_that_ran(tiny_config, tmp_path):
    run, _, _ = run_tiny(tiny_config("t_max=0.1", "machine.backend=torch"), tmp_path)
    assert run.machine.hparams.backend == "torch"
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert (info["backend"], info["backend_reason"]) == ("torch", "requested")
    assert info["config"]["machine"]["backend"] == "torch"
