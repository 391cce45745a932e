"""The alpha-collapse test's figure: q_l* of every size, the spread and the error bars
(`analysis.collapse`'s profiles and statistics)."""

from __future__ import annotations

import matplotlib
import pandas as pd
from matplotlib.figure import Figure

from tdlm_lightning.analysis.plots import INV_E, subplots


def plot_collapse(profiles: pd.DataFrame, statistics: pd.DataFrame) -> Figure:
    """Top: q_l* against l for every size (M, N), one panel per data kind, with the 1/e line.
    Bottom: the spread between the sizes and the rms error bar per layer, and chi2/dof."""
    kinds = sorted(profiles.data.unique())
    fig, axes = subplots(2, len(kinds), figsize=(5 * len(kinds), 7), squeeze=False, sharex=True,
                         gridspec_kw={"height_ratios": [2, 1]})
    cmap = matplotlib.colormaps["viridis"]
    for column, data in enumerate(kinds):
        top, bottom = axes[0, column], axes[1, column]
        runs = profiles[profiles.data == data]
        sizes = runs[["M", "N"]].drop_duplicates().sort_values("N")
        for k, (m, n) in enumerate(sizes.itertuples(index=False)):
            rows = runs[(runs.M == m) & (runs.N == n)]
            top.errorbar(rows.layer, rows.q_star, yerr=rows.q_star_sem.fillna(0), marker="o", ms=3, capsize=2,
                         color=cmap(k / max(1, len(sizes) - 1)), label=f"M = {m}, N = {n}")
        top.axhline(INV_E, color="r", ls="--", lw=0.8, label="1/e")
        alpha = float(sizes.M.iloc[0]) / float(sizes.N.iloc[0])
        top.set(ylabel="q_l*", title=f"data = {data}, alpha = {alpha:g}")
        top.legend(fontsize=7)
        st = statistics[(statistics.data == data) & (statistics.layer > 0)]
        total = statistics[(statistics.data == data) & (statistics.layer == 0)].iloc[0]
        bottom.plot(st.layer, st.spread, "o-k", ms=3, label="spread between sizes (std)")
        bottom.plot(st.layer, st.error, "s--", color="grey", ms=3, label="error bar (rms sem)")
        chi2 = f"chi2/dof = {total.chi2:.3g}/{int(total.dof)}, p = {total.p_value:.2g}"
        bottom.set(xlabel="layer l", ylabel="q_l* spread", title=chi2)
        bottom.legend(fontsize=7)
    fig.tight_layout()
    return fig
