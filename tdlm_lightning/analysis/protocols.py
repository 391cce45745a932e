"""The temperature protocols of a sweep side by side: the bath's and the kinetic kT, E(t)/E(0)
and A(t) of each `dynamics.schedule.kind` (docs/temperature_protocols.md).

Reads the stacked tidy metrics and the run table of `tdlm_lightning.analysis.sweep`; nothing is
recomputed. Each curve is the mean over a run's samples.
"""

from __future__ import annotations

import pandas as pd

QUANTITIES = ("bath_temperature", "kinetic_temperature", "energy_ratio", "test_accuracy_sign", "test_accuracy_tanh")


def protocol_table(metrics: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """The curves of `QUANTITIES` (total, layer 0, t > 0) of every run, labelled by its protocol."""
    rows = metrics[metrics.quantity.isin(QUANTITIES) & (metrics.layer == 0) & (metrics.t > 0)]
    rows = rows.merge(runs[["run", "schedule"]], on="run")
    return rows[["run", "schedule", "quantity", "t", "mean", "sem"]].sort_values(["run", "quantity", "t"])
