"""The temperature protocols of a sweep side by side (`analysis.protocols`'s table)."""

from __future__ import annotations

import pandas as pd
from matplotlib.figure import Figure

from tdlm_lightning.analysis.plots import subplots


def plot_protocols(table: pd.DataFrame) -> Figure:
    """kT(t) (solid: the bath, dotted: kinetic), E(t)/E(0) and A(t) (solid: sign, dashed: tanh
    network) against log t, one colour per protocol."""
    fig, (ax_t, ax_e, ax_a) = subplots(1, 3, figsize=(15, 4))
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
