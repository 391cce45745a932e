"""The run's tidy table: one row per quantity, layer, waiting time and measurement time.

Columns (all runs, all observers):
    quantity  name, e.g. "energy", "energy_ratio", "test_accuracy_sign", "S2", "c", "Q"
    layer     1..L for per-layer values; 0 for the total (energies) or the global average
              over layers (correlations); 0 also for quantities without a layer
    t_w       waiting time in MD time (0 for quantities measured from t = 0)
    t         MD time since t_w (for t_w = 0 this is the absolute MD time step * dt)
    step      absolute MD step of the measurement
    mean, sem mean over samples and its standard error (NaN with a single sample)
    n         number of samples behind the mean
The table lives in memory (and in checkpoints) and is rewritten atomically to metrics.csv.
"""

from __future__ import annotations

import os
from typing import Any

import pandas as pd

from tdlm_lightning.io.atomic import atomic_write_csv

COLUMNS = ("quantity", "layer", "t_w", "t", "step", "mean", "sem", "n")


class MetricsTable:
    """Rows of the tidy table; append-only, checkpointable, written atomically."""

    def __init__(self) -> None:
        self.rows: list[tuple[Any, ...]] = []

    def add(self, quantity: str, layer: int, t_w: float, t: float, step: int,
            mean: float, sem: float, n: int) -> None:
        self.rows.append((quantity, int(layer), float(t_w), float(t), int(step), float(mean), float(sem), int(n)))

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows, columns=list(COLUMNS))

    def latest(self, quantity: str, layer: int = 0) -> float | None:
        """The most recent mean of a quantity (for progress displays)."""
        for row in reversed(self.rows):
            if row[0] == quantity and row[1] == layer:
                return row[5]
        return None

    def write_csv(self, path: str | os.PathLike) -> None:
        atomic_write_csv(path, self.frame())

    def state_dict(self) -> dict[str, Any]:
        return {"rows": list(self.rows)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rows = [tuple(r) for r in state["rows"]]
