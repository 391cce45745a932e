"""The run recorder: the one place measurements go, to the tidy table and to the loggers."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from tdlm_lightning.io.records import MetricsTable
from tdlm_lightning.io.run_dir import RunDir
from tdlm_lightning.physics.observables import mean_and_sem, sample_means
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.sharding import whole_replicas


class ScalarLogger(Protocol):
    """Where scalars go besides the table (a Lightning or TensorBoard logger has this method)."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None: ...


def elapsed(view: SimulationView, since_step: int) -> float:
    """MD time from step `since_step` to the view's step, in whole steps (so equal for every
    waiting time at equal step gaps)."""
    return (view.step - since_step) * view.settings["dt"]


class RunRecorder:
    """Collects rows from the other reporters, logs them against the MD step, writes metrics.csv.

    Reporters call `record_replicas` (per-replica values, averaged within samples and then over
    samples) or `record` (ready statistics). The recorder is listed after them and flushes once
    per stop that recorded something (one call of each logger per x-axis step and one atomic
    rewrite of the tidy file), never per MD step; rank 0 of a shared run alone writes.
    """

    def __init__(self, run_dir: str | Path, loggers: Sequence[ScalarLogger] = ()) -> None:
        self.run_dir = RunDir(run_dir)
        self.loggers = list(loggers)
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

    def record_replicas(self, view: SimulationView, quantity: str, values: Tensor, layers: list[int],
                        tag_of_layer: dict[int, str | None], t_w: float = 0.0, t_w_step: int = 0) -> np.ndarray:
        """Per-replica values [R, len(layers)] -> one row per layer; returns [mean, sem] x layers.

        `t_w` labels the rows; the time since it is counted from its MD step `t_w_step`. With the
        replicas shared over processes, `values` is this rank's block and the rows are of all of them.
        """
        per_sample = sample_means(whole_replicas(view.shards, values), view.n_samples, view.n_replicas)
        mean, sem = mean_and_sem(per_sample)
        stats = torch.stack([mean, sem]).double().cpu().numpy()
        t = elapsed(view, t_w_step)
        for k, layer in enumerate(layers):
            self.record(tag_of_layer.get(layer), quantity, layer, t_w, t, view.step,
                        stats[0, k], stats[1, k], view.n_samples)
        return stats

    def next_step(self, step: int) -> None:
        return None  # it writes where the others measured

    def report(self, view: SimulationView) -> None:
        """Send pending scalars to every logger and rewrite the tidy file, if anything is new."""
        if view.shards.rank == 0:
            for step, metrics in sorted(self._pending.items()):
                for logger in self.loggers:
                    logger.log_metrics(metrics, step=step)
            if self._dirty:
                self.table.write_csv(self.run_dir.metrics)
        self._pending = {}
        self._dirty = False

    def state_dict(self) -> dict[str, Any]:
        return self.table.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.table.load_state_dict(state_dict)
