"""The temperature protocols of a sweep side by side: the bath's and the kinetic kT, E(t)/E(0)
and A(t) of each `dynamics.schedule.kind` (docs/temperature_protocols.md).

Reads the stacked tidy metrics and the run table of `tdlm_lightning.analysis.sweep`; nothing is
recomputed. Each curve is the mean over a run's samples.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

QUANTITIES = ("bath_temperature", "kinetic_temperature", "energy_ratio", "test_accuracy_sign", "test_accuracy_tanh")


def protocol_table(metrics: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """The curves of `QUANTITIES` (total, layer 0, t > 0) of every run, labelled by its protocol."""
    rows = metrics[metrics.quantity.isin(QUANTITIES) & (metrics.layer == 0) & (metrics.t > 0)]
    rows = rows.merge(runs[["run", "schedule"]], on="run")
    return rows[["run", "schedule", "quantity", "t", "mean", "sem"]].sort_values(["run", "quantity", "t"])


def plot_protocols(table: pd.DataFrame) -> plt.Figure:
    """kT(t) (solid: the bath, dotted: kinetic), E(t)/E(0) and A(t) (solid: sign, dashed: tanh
    network) against log t, one colour per protocol."""
    fig, (ax_t, ax_e, ax_a) = plt.subplots(1, 3, figsize=(15, 4))
    runs = table.drop_duplicates("run")[["run", "schedule"]].reset_index(drop=True)
    for k, (run, kind) in enumerate(runs.itertuples(index=False)):
        rows = table[table.run == run]

        def curve(quantity: str) -> pd.DataFrame:
            return rows[rows.quantity == quantity]

        color = f"C{k}"
        bath, kinetic = curve("bath_temperature"), curve("kinetic_temperature")
        ax_t.loglog(bath.t, bath["mean"], color=color, label=kind)
        ax_t.loglog(kinetic.t, kinetic["mean"], ":", color=color)
        energy = curve("energy_ratio")
        ax_e.loglog(energy.t, energy["mean"], color=color, label=kind)
        for quantity, style in (("test_accuracy_sign", "-"), ("test_accuracy_tanh", "--")):
            accuracy = curve(quantity)
            ax_a.semilogx(accuracy.t, accuracy["mean"], style, color=color)
    ax_t.set(xlabel="t (MD time)", ylabel="kT (solid: bath, dotted: kinetic)")
    ax_t.legend(fontsize=8)
    ax_e.set(xlabel="t (MD time)", ylabel="E(t)/E(0)")
    ax_a.axhline(0.5, color="grey", lw=0.5, ls=":")
    ax_a.set(xlabel="t (MD time)", ylabel="A(t) (solid: sign, dashed: tanh)", ylim=(0, 1.02))
    fig.tight_layout()
    return fig
