"""The run recorder: the one place measurements go, to the tidy table and to the loggers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor

from tdlm_lightning.io.records import MetricsTable
from tdlm_lightning.io.run_dir import RunDir
from tdlm_lightning.lightning.sharding import whole_replicas
from tdlm_lightning.physics.observables import mean_and_sem, sample_means


def elapsed(machine: Any, since_step: int) -> float:
    """MD time from step `since_step` to the machine's step, in whole steps (so equal for every
    waiting time at equal step gaps)."""
    return (machine.md_step - since_step) * machine.hparams.dt


class RunRecorder(L.Callback):
    """Collects rows from the observers, logs them against the MD step, writes metrics.csv.

    Observers call `record_replicas` (per-replica values, averaged within samples and then over
    samples) or `record` (ready statistics). The recorder comes after the observers in the
    callback list and flushes once per measurement time (one logger call per x-axis step and one
    atomic rewrite of the tidy file), never per MD step.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = RunDir(run_dir)
        self.table = MetricsTable()
        self._pending: dict[int, dict[str, float]] = {}
        self._dirty = False

    def record(self, tag: str, quantity: str, layer: int, t_w: float, t: float, step: int,
               mean: float, sem: float, n: int) -> None:
        """One row of the tidy table; `tag` names the TensorBoard scalar (None: table only)."""
        self.table.add(quantity, layer, t_w, t, step, mean, sem, n)
        self._dirty = True
        if tag is not None:
            self.log_scalar(tag, mean, step)

    def log_scalar(self, tag: str, value: float, step: int) -> None:
        """A logger-only scalar at an x-axis step of the caller's choice (e.g. a log-time index)."""
        self._pending.setdefault(step, {})[tag] = value

    def record_replicas(self, machine: Any, quantity: str, values: Tensor, layers: list[int],
                        tag_of_layer: dict[int, str | None], t_w: float = 0.0, t_w_step: int = 0) -> np.ndarray:
        """Per-replica values [R, len(layers)] -> one row per layer; returns [mean, sem] x layers.

        `t_w` labels the rows; the time since it is counted from its MD step `t_w_step`. With the
        replicas shared over processes, `values` is this rank's block and the rows are of all of them.
        """
        per_sample = sample_means(whole_replicas(machine, values), machine.n_samples, machine.n_replicas)
        mean, sem = mean_and_sem(per_sample)
        stats = torch.stack([mean, sem]).double().cpu().numpy()
        t = elapsed(machine, t_w_step)
        for k, layer in enumerate(layers):
            self.record(tag_of_layer.get(layer), quantity, layer, t_w, t, machine.md_step,
                        stats[0, k], stats[1, k], machine.n_samples)
        return stats

    def flush(self, trainer: L.Trainer) -> None:
        """Send pending scalars to every logger and rewrite the tidy file, if anything is new."""
        if trainer.is_global_zero:
            for step, metrics in sorted(self._pending.items()):
                for logger in trainer.loggers:
                    logger.log_metrics(metrics, step=step)
            if self._dirty:
                self.table.write_csv(self.run_dir.metrics)
        self._pending = {}
        self._dirty = False

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.flush(trainer)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        self.flush(trainer)

    def state_dict(self) -> dict[str, Any]:
        return self.table.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.table.load_state_dict(state_dict)
