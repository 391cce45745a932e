"""Sweep-level figures, each returned with the table drawn in it (the CLI saves both).

Inputs are the frames of `tdlm_lightning.analysis.sweep` (the run table, the stacked tidy
metrics, layers and relaxation tables) and a run's overlap arrays; nothing is recomputed from
trajectories. Starred values (c*, C*, q*, Q*) at a t* common to all t_w are read off the measured
curves by linear interpolation in ln t, as `relaxation_time` reads tau.
"""

from __future__ import annotations

import math

import matplotlib
import numpy as np
import pandas as pd

from matplotlib.figure import Figure

from tdlm_lightning.analysis.overlap_structure import cluster_overlap_matrix, overlap_histogram, pq_split
from tdlm_lightning.analysis.phases import fit_xi_vs_ln_alpha
from tdlm_lightning.analysis.plots import INV_E, subplots
from tdlm_lightning.analysis.plots.overlaps import plot_clustered_overlap, plot_pq

TRAINING_QUANTITIES = ("energy_ratio", "test_accuracy_sign", "test_accuracy_tanh")


def _label(key: str, value: float) -> str:
    return f"ln alpha = {value:.2f}" if key == "ln_alpha" else f"{key} = {value:g}"


def final_table(runs: pd.DataFrame) -> pd.DataFrame:
    """E*, A* (sign and tanh networks, with sem) and xi_s per finished run, sorted by ln alpha."""
    cols = ["run", "ln_alpha", "M", "N", "L", "T", "t_w", "energy_ratio_final", "test_accuracy_sign_final",
            "test_accuracy_sign_final_sem", "test_accuracy_tanh_final", "test_accuracy_tanh_final_sem", "xi_s"]
    return runs.loc[runs.status == "finished", cols].sort_values(["ln_alpha", "run"]).reset_index(drop=True)


def plot_final_vs_alpha(table: pd.DataFrame) -> Figure:
    """E*(ln alpha) and A*(ln alpha) of both test networks (Fig. 2e-f)."""
    fig, (ax_e, ax_a) = subplots(1, 2, figsize=(10, 4))
    ax_e.semilogy(table.ln_alpha, table.energy_ratio_final, "o-k")
    ax_e.set(xlabel=r"$\ln \alpha$", ylabel="E*/E(0)", title="training energy at t*")
    for name, label in (("sign", "sign network"), ("tanh", "tanh network")):
        ax_a.errorbar(table.ln_alpha, table[f"test_accuracy_{name}_final"],
                      yerr=table[f"test_accuracy_{name}_final_sem"].fillna(0), marker="o", label=label)
    ax_a.axhline(0.5, color="grey", lw=0.5, ls=":")
    ax_a.set(xlabel=r"$\ln \alpha$", ylabel="A*", ylim=(0, 1.02), title="test accuracy at t*")
    ax_a.legend()
    fig.tight_layout()
    return fig


def training_series(metrics: pd.DataFrame, key: str) -> pd.DataFrame:
    """E(t)/E(0) and both A(t) (total, layer 0) of every run, labelled by the series key."""
    rows = metrics[metrics.quantity.isin(TRAINING_QUANTITIES) & (metrics.layer == 0) & (metrics.t > 0)]
    return rows[["run", key, "quantity", "t", "mean", "sem"]].sort_values([key, "run", "quantity", "t"])


def plot_training_series(table: pd.DataFrame, key: str) -> Figure:
    """E(t)/E(0) and A(t) (solid: sign, dashed: tanh network), one colour per value of key (S1, S6)."""
    fig, (ax_e, ax_a) = subplots(1, 2, figsize=(10, 4))
    runs = table.drop_duplicates("run")[["run", key]].reset_index(drop=True)
    cmap = matplotlib.colormaps["viridis"]
    for k, (run, value) in enumerate(runs.itertuples(index=False)):
        color = cmap(k / max(1, len(runs) - 1))
        rows = table[table.run == run]
        e = rows[rows.quantity == "energy_ratio"]
        ax_e.loglog(e.t, e["mean"], color=color, label=_label(key, value))
        for name, style in (("test_accuracy_sign", "-"), ("test_accuracy_tanh", "--")):
            a = rows[rows.quantity == name]
            ax_a.semilogx(a.t, a["mean"], style, color=color)
    ax_e.set(xlabel="t (MD time)", ylabel="E(t)/E(0)")
    ax_e.legend(fontsize=7)
    ax_a.axhline(0.5, color="grey", lw=0.5, ls=":")
    ax_a.set(xlabel="t (MD time)", ylabel="A(t) (solid: sign, dashed: tanh)", ylim=(0, 1.02))
    fig.tight_layout()
    return fig


def plot_q_profiles(layers: pd.DataFrame, key: str = "ln_alpha") -> Figure:
    """q_l* against l, one colour per run labelled by key (solid: raw, dashed: self-normalised), the
    collapsed layers crossed, with the 1/e liquid/solid line (Figs. 3d, S5, S6c)."""
    fig, ax = subplots(figsize=(5.5, 4))
    runs = layers.drop_duplicates("run")[["run", key]].sort_values(key)
    cmap = matplotlib.colormaps["viridis"]
    for k, (run, value) in enumerate(runs.itertuples(index=False)):
        rows = layers[layers.run == run]
        color = cmap(k / max(1, len(runs) - 1))
        ax.errorbar(rows.layer, rows.q_star, yerr=rows.q_star_sem.fillna(0), marker="o", ms=3, color=color,
                    label=_label(key, value))
        if "q_star_normalised" in rows and rows.q_star_normalised.notna().any():
            ax.plot(rows.layer, rows.q_star_normalised, ls="--", marker="o", ms=3, mfc="none", color=color)
    collapsed = layers[layers.phase == "collapsed"]
    if not collapsed.empty:
        ax.plot(collapsed.layer, collapsed.q_star, "kx", ms=7, label="collapsed")
    ax.axhline(INV_E, color="r", ls="--", lw=0.8, label="1/e")
    ax.set(xlabel="layer l", ylabel="q_l* (solid), q_l* / sqrt(q_l^aa q_l^bb) (dashed)",
           title="replica overlap at t*")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def xi_fit_table(xi: pd.DataFrame) -> pd.DataFrame:
    """The least-squares line xi_s = slope ln alpha + intercept (Eq. 1), one row."""
    fit = fit_xi_vs_ln_alpha(xi.ln_alpha.to_numpy(), xi.xi_s.to_numpy())
    return pd.DataFrame([{**fit, "n_runs": len(xi)}])


def plot_phase_diagram(layers: pd.DataFrame, xi: pd.DataFrame, fit: pd.DataFrame) -> Figure:
    """ln alpha vs l coloured by q_l* and by the self-normalised q_l*, each with its 1/e contour and
    the collapsed layers crossed, and xi_s(ln alpha) with its fit (Fig. 1b).

    Runs sharing a ln alpha (seeds) are averaged; a cell is crossed where at least half of them
    call the layer collapsed. The fit's band is +-1 standard error of the line,
    sqrt(s^2 (1/n + (x - mean x)^2 / Sxx)) with s^2 = slope_stderr^2 Sxx.
    """
    cells = layers.assign(ln_alpha=layers.ln_alpha.round(6), collapsed=(layers.phase == "collapsed").astype(float))
    if "q_star_normalised" not in cells:  # a layers.csv without the column
        cells["q_star_normalised"] = np.nan
    cells = cells.groupby(["ln_alpha", "layer"])[["q_star", "q_star_normalised", "collapsed"]].mean()
    x = np.sort(cells.index.get_level_values(0).unique().to_numpy())
    fig, (ax_p, ax_n, ax_x) = subplots(1, 3, figsize=(15, 4.2))
    for ax, column, name in ((ax_p, "q_star", "q_l*"), (ax_n, "q_star_normalised", "q_l* / sqrt(q_l^aa q_l^bb)")):
        _phase_panel(fig, ax, cells, column, name)
    ax_x.plot(xi.ln_alpha, xi.xi_s, "o", color="k", label=r"$\xi_s$ per run")
    f = fit.iloc[0]
    line = np.linspace(x.min(), x.max(), 50)
    ax_x.plot(line, f.slope * line + f.intercept, "r-",
              label=f"fit: slope {f.slope:.2f} +- {f.slope_stderr:.2f}")
    if math.isfinite(f.slope_stderr):
        n, xs = len(xi), xi.ln_alpha.to_numpy()
        sxx = float(((xs - xs.mean()) ** 2).sum())
        band = f.slope_stderr * np.sqrt(sxx / n + (line - xs.mean()) ** 2)
        ax_x.fill_between(line, f.slope * line + f.intercept - band, f.slope * line + f.intercept + band,
                          color="r", alpha=0.2)
    ax_x.set(xlabel=r"$\ln \alpha$", ylabel=r"$\xi_s$", title=r"solid depth (Eq. 1: $\xi_s \sim \ln \alpha$)")
    ax_x.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _phase_panel(fig: Figure, ax: Axes, cells: pd.DataFrame, column: str, name: str) -> None:
    """One (ln alpha, l) map of `column` with its 1/e contour, collapsed cells crossed."""
    grid = cells[column].unstack("layer").sort_index()
    x, l = grid.index.to_numpy(), grid.columns.to_numpy()
    values = np.ma.masked_invalid(grid.to_numpy(dtype=float).T)
    mesh = ax.pcolormesh(_edges(x), _edges(l.astype(float)), values, cmap="viridis_r", vmin=0, vmax=1)
    if x.size >= 2 and l.size >= 2 and values.count() == values.size:
        ax.contour(x, l, values, levels=[INV_E], colors="r", linewidths=1.5)
    crossed = cells[cells.collapsed >= 0.5].index.to_frame(index=False)
    if not crossed.empty:
        ax.plot(crossed.ln_alpha, crossed.layer, "X", ms=8, mfc="w", mec="k", ls="none", label="collapsed")
        ax.legend(fontsize=7)
    fig.colorbar(mesh, ax=ax, label=name)
    ax.set(xlabel=r"$\ln \alpha$", ylabel="layer l", title=f"{name} (red: 1/e)")


def _edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges halfway between sorted centres (a single centre gets a unit cell)."""
    if centres.size == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    mid = (centres[1:] + centres[:-1]) / 2
    return np.concatenate([[2 * centres[0] - mid[0]], mid, [2 * centres[-1] - mid[-1]]])


def plot_relaxation_vs_tw(taus: pd.DataFrame, column: str = "tau") -> Figure:
    """tau_l^c(t_w) and tau_l^C(t_w), one line per layer (Figs. 3b, S3); NaN taus (no 1/e crossing) are gaps.

    `column` "tau" is the paper's definition, "tau_normalised" the 1/e time of c(t, t_w)/c(0, t_w).
    """
    fig, axes = subplots(1, 2, figsize=(10, 4))
    cmap = matplotlib.colormaps["viridis"]
    for ax, quantity in zip(axes, ("c", "C")):
        rows = taus[(taus.quantity == quantity) & (taus.layer > 0)]
        layers = sorted(rows.layer.unique())
        for k, layer in enumerate(layers):
            r = rows[rows.layer == layer].sort_values("t_w")
            ax.loglog(r.t_w, r[column], "o-", ms=3, color=cmap(k / max(1, len(layers) - 1)), label=f"l={layer}")
        what = f"{quantity}_l(tau, t_w)" + (f" / {quantity}_l(0, t_w)" if column == "tau_normalised" else "")
        ax.set(xlabel="t_w (MD time)", ylabel=rf"$\tau_l^{quantity}$", title=f"{what} = 1/e")
        if layers:
            ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def value_at(t: np.ndarray, y: np.ndarray, t_star: float) -> float:
    """y at t_star, interpolated linearly in ln t between the measurements that bracket it (NaN outside)."""
    if t_star <= 0 or t.size == 0 or t_star < t.min() or t_star > t.max():
        return math.nan
    return float(np.interp(math.log(t_star), np.log(t), y))


def starred_vs_tw(metrics: pd.DataFrame) -> pd.DataFrame:
    """c*, C*, q*, Q* (global, layer 0) per t_w at the largest t reached after every t_w (Fig. 2h).

    Returns run, quantity, t_w, t_star, value; t_star = min over curves of their last t.
    """
    rows = metrics[metrics.quantity.isin(("c", "C", "q", "Q")) & (metrics.layer == 0) & (metrics.t > 0)]
    curves = rows.groupby(["run", "quantity", "t_w"])
    t_star = float(curves.t.max().min())
    records = []
    for (run, quantity, t_w), curve in curves:
        curve = curve.sort_values("t")
        records.append({"run": run, "quantity": quantity, "t_w": t_w, "t_star": t_star,
                        "value": value_at(curve.t.to_numpy(), curve["mean"].to_numpy(), t_star)})
    return pd.DataFrame(records).sort_values(["quantity", "t_w"]).reset_index(drop=True)


def plot_starred_vs_tw(table: pd.DataFrame) -> Figure:
    """c*, C*, q*, Q* against t_w on a log axis (Fig. 2h)."""
    fig, ax = subplots(figsize=(5.5, 4))
    for quantity, rows in table.groupby("quantity"):
        rows = rows.sort_values("t_w")
        ax.semilogx(rows.t_w, rows.value, "o-", label=f"{quantity}*")
    ax.set(xlabel="t_w (MD time)", ylabel=f"value at t* = {table.t_star.iloc[0]:g}", title="aging of the plateaus")
    ax.legend()
    fig.tight_layout()
    return fig


def pq_table(overlaps: dict[str, np.ndarray], bins: int = 30) -> pd.DataFrame:
    """P(Q_l^ab) of every layer at the last saved time, split into same-sample and cross-sample pairs.

    Rows: layer, pairs (all | same sample | different samples), bin_left, bin_right, density, n_pairs;
    the parts share the edges of the total and are weighted by their share of pairs, as in `plot_pq`.
    """
    Q, n_s, n_r = overlaps["Q"][-1], int(overlaps["n_samples"]), int(overlaps["n_replicas"])
    records = []
    for k in range(Q.shape[0]):
        within, cross = pq_split(Q[k], n_s, n_r)
        total = np.concatenate([within, cross])
        density, edges = overlap_histogram(total, bins=bins)
        parts = {"all": (total, density)}
        for name, values in (("same sample", within), ("different samples", cross)):
            if values.size:
                parts[name] = (values, overlap_histogram(values, bins=edges)[0] * values.size / total.size)
        for name, (values, dens) in parts.items():
            records += [{"layer": k + 1, "pairs": name, "bin_left": edges[i], "bin_right": edges[i + 1],
                         "density": dens[i], "n_pairs": values.size} for i in range(dens.size)]
    return pd.DataFrame(records)


def plot_pq_layers(overlaps: dict[str, np.ndarray], bins: int = 30) -> Figure:
    """P(Q_l^ab) per layer l = 1..L at the last saved time (Fig. 4a,d; S7-S9)."""
    Q, n_s, n_r = overlaps["Q"][-1], int(overlaps["n_samples"]), int(overlaps["n_replicas"])
    n_layers = Q.shape[0]
    cols = min(5, n_layers)
    rows = math.ceil(n_layers / cols)
    fig, axes = subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= n_layers:
            ax.set_axis_off()
            continue
        plot_pq(*pq_split(Q[k], n_s, n_r), ax, bins=bins)
        ax.set_title(f"l = {k + 1}", fontsize=9)
        ax.legend(fontsize=5)
    fig.suptitle(f"P(Q_l^ab) at t - t_w = {float(overlaps['t'][-1]):g}, t_w = {float(overlaps['t_w']):g}")
    fig.tight_layout()
    return fig


def clustered_table(overlaps: dict[str, np.ndarray]) -> pd.DataFrame:
    """The clustered overlap matrices of every layer as long rows: layer, row, col, replica_row,
    replica_col, sample_row, sample_col, Q (complete linkage on 1 - Q, Appendix F)."""
    Q, sample = overlaps["Q"][-1], overlaps["sample_of_replica"]
    frames = []
    for k in range(Q.shape[0]):
        clustered = cluster_overlap_matrix(Q[k])
        order = clustered["order"]
        rr, cc = np.meshgrid(np.arange(order.size), np.arange(order.size), indexing="ij")
        frames.append(pd.DataFrame({"layer": k + 1, "row": rr.ravel(), "col": cc.ravel(),
                                    "replica_row": order[rr].ravel(), "replica_col": order[cc].ravel(),
                                    "sample_row": sample[order[rr]].ravel(), "sample_col": sample[order[cc]].ravel(),
                                    "Q": clustered["sorted_matrix"].ravel()}))
    return pd.concat(frames, ignore_index=True)


def plot_clustered_layers(overlaps: dict[str, np.ndarray]) -> Figure:
    """Every layer's clustered overlap matrix with its dendrogram to the left (Fig. 4b,c,e,f)."""
    Q = overlaps["Q"][-1]
    n_layers = Q.shape[0]
    cols = min(5, n_layers)
    rows = math.ceil(n_layers / cols)
    fig, axes = subplots(rows, 2 * cols, figsize=(3.4 * cols, 2.9 * rows), squeeze=False,
                         gridspec_kw={"width_ratios": [1, 3] * cols})
    for k in range(rows * cols):
        ax_d, ax_m = axes[k // cols, 2 * (k % cols)], axes[k // cols, 2 * (k % cols) + 1]
        if k >= n_layers:
            ax_d.set_axis_off()
            ax_m.set_axis_off()
            continue
        image = plot_clustered_overlap(Q[k], ax_m, ax_d, title=f"l = {k + 1}")
        fig.colorbar(image, ax=ax_m, fraction=0.046)
    fig.suptitle(f"Q_l^ab sorted by complete linkage, t - t_w = {float(overlaps['t'][-1]):g}")
    fig.tight_layout()
    return fig
