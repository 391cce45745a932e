"""Matplotlib figures of a run's tidy table, drawn at the end of a run.

TensorBoard has no log-x axis, so the aging curves are drawn here against log t.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import matplotlib
import pandas as pd
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from torch import Tensor

from tdlm_lightning.analysis.plots import INV_E, subplots




def _rows(frame: pd.DataFrame, quantity: str, positive_t: bool = True) -> pd.DataFrame:
    rows = frame[frame.quantity == quantity]
    return rows[rows.t > 0] if positive_t else rows


def plot_training(frame: pd.DataFrame) -> Figure:
    """E(t)/E(0) (total and per layer) and both test accuracies against MD time, log axes."""
    fig, (ax_e, ax_a) = subplots(1, 2, figsize=(10, 4))
    for layer, rows in _rows(frame, "energy_ratio").groupby("layer"):
        style = dict(color="k", lw=2, label="total") if layer == 0 else dict(lw=0.8, alpha=0.7, label=f"l={layer}")
        ax_e.loglog(rows.t, rows["mean"], **style)
    ax_e.set(xlabel="t (MD time)", ylabel="E(t)/E(0)", title="training energy")
    ax_e.legend(fontsize=6, ncol=2)
    for name, label in (("test_accuracy_sign", "sign network"), ("test_accuracy_tanh", "tanh network")):
        rows = _rows(frame, name)
        ax_a.errorbar(rows.t, rows["mean"], yerr=rows["sem"].fillna(0), label=label, lw=1)
    ax_a.set_xscale("log")
    ax_a.axhline(0.5, color="grey", lw=0.5, ls=":")
    ax_a.set(xlabel="t (MD time)", ylabel="test accuracy A(t)", ylim=(0, 1.02), title="generalisation")
    ax_a.legend()
    fig.tight_layout()
    return fig


def _draw_layers(ax: Axes, rows: pd.DataFrame, lines: tuple[tuple[float, str], ...] = ((INV_E, "1/e"),)) -> None:
    """One line per layer (layer 0 as the dashed global mean) against log t, with horizontal reference lines."""
    cmap = matplotlib.colormaps["viridis"]
    layers = sorted(l for l in rows.layer.unique() if l > 0)
    for k, layer in enumerate(layers):
        r = rows[rows.layer == layer]
        ax.plot(r.t, r["mean"], color=cmap(k / max(1, len(layers) - 1)), lw=1, label=f"l={layer}")
    glob = rows[rows.layer == 0]
    ax.plot(glob.t, glob["mean"], color="k", lw=2, ls="--", label="global")
    for (value, label), style in zip(lines, (":", "-.")):
        ax.axhline(value, color="r", lw=0.6, ls=style, label=label)
    ax.set_xscale("log")
    ax.legend(fontsize=6, ncol=2)


def _layer_figure(rows: pd.DataFrame, lines: tuple[tuple[float, str], ...] = ((INV_E, "1/e"),),
                  **labels: str) -> Figure:
    """`_draw_layers` on a figure of its own."""
    fig, ax = subplots(figsize=(5.5, 4))
    _draw_layers(ax, rows, lines)
    ax.set(**labels)
    fig.tight_layout()
    return fig


def plot_layer_curves(frame: pd.DataFrame, quantity: str, t_w: float) -> Figure:
    """One correlation (c, C, q, Q, q_test) against t for every layer at one t_w (Fig. 3a,c; S4)."""
    rows = _rows(frame, quantity)
    return _layer_figure(rows[rows.t_w == t_w], xlabel="t - t_w (MD time)", ylabel=f"{quantity}_l(t, t_w)",
                         title=f"{quantity}, t_w = {t_w:g}")


def plot_teacher_overlap(frame: pd.DataFrame, quantity: str) -> Figure:
    """The teacher-student overlap R_l(t) ("R", weights) or R^S_l(t) ("R_S", spins) of every layer from t = 0."""
    what = "weights J_l" if quantity == "R" else "hidden spins S_l"
    return _layer_figure(_rows(frame, quantity), xlabel="t (MD time)", ylabel=f"{quantity}_l(t)",
                         title=f"teacher-student overlap of the {what}")


Lines = Sequence[tuple[float, str]]
"""Horizontal reference lines (value, label), e.g. `analysis.phases.SIZE_LINES`."""


def plot_mean_square(frame: pd.DataFrame, lines: Lines = ()) -> Figure:
    """<S_l^2>(t) of every hidden layer from t = 0, against reference ``lines`` (the phase rule's)."""
    return _layer_figure(_rows(frame, "S2"), lines, xlabel="t (MD time)", ylabel="<S_l^2>(t)",
                         title="mean square of the spins")


def plot_small_fields(frame: pd.DataFrame) -> Figure:
    """The share of local fields |h_l| < 0.1 of every hidden layer from t = 0."""
    return _layer_figure(_rows(frame, "small_fields"), (), xlabel="t (MD time)", ylabel="share of |h_l| < 0.1",
                         title="small local fields h_l = J_l S_(l-1)")


def _mark_spawn(ax: Axes, frame: pd.DataFrame) -> None:
    """A vertical line at the replica spawn, labelled with its quench depth T_kin(t_w) / kT."""
    quench = frame[(frame.quantity == "quench_depth") & (frame.layer == 0)]
    for row in quench.itertuples():
        ax.axvline(row.t_w, color="0.5", lw=0.8, ls="--", label=f"spawn, T_kin/kT = {row.mean:.3g}")


def plot_cooling(frame: pd.DataFrame, lines: Lines = ()) -> Figure:
    """E/E0, the kinetic temperature against the bath's, and <S_l^2> on one time axis from t = 0:
    whether the machine has cooled to kT, and what its spins' size did meanwhile."""
    fig, (ax_e, ax_t, ax_s) = subplots(1, 3, figsize=(14, 4), sharex=True)
    energy = _rows(frame, "energy_ratio")
    energy = energy[energy.layer == 0]
    ax_e.loglog(energy.t, energy["mean"], color="k")
    ax_e.set(xlabel="t (MD time)", ylabel="E(t)/E(0)", title="training energy")
    for name, style in (("kinetic_temperature", dict(color="k", label="T_kin")),
                        ("bath_temperature", dict(color="r", ls="--", label="bath kT"))):
        rows = _rows(frame, name)
        ax_t.plot(rows.t, rows["mean"], **style)
    ax_t.set(xscale="log", yscale="log", xlabel="t (MD time)", ylabel="kT", title="kinetic against bath temperature")
    _draw_layers(ax_s, _rows(frame, "S2"), lines)
    ax_s.set(xlabel="t (MD time)", ylabel="<S_l^2>(t)", title="mean square of the spins")
    for ax in (ax_e, ax_t, ax_s):
        _mark_spawn(ax, frame)
    ax_t.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_spin_histograms(counts: Tensor, time: float, small_fields: pd.DataFrame | None = None) -> Figure:
    """P(S_l) of every hidden layer at the end of the run from `counts` [L-1, bins] over [-1, 1],
    each panel titled with the layer's share of small fields |h_l| < 0.1 (rows of that quantity)."""
    n_layers, bins = counts.shape
    columns = min(n_layers, 5)
    rows = -(-n_layers // columns)
    fig, axes = subplots(rows, columns, figsize=(2.6 * columns, 2.2 * rows), squeeze=False, sharex=True)
    edges = torch.linspace(-1, 1, bins + 1, dtype=torch.float64)
    width = 2 / bins
    for l, ax in enumerate(axes.flat, start=1):
        if l > n_layers:
            ax.axis("off")
            continue
        density = counts[l - 1] / (counts[l - 1].sum().clamp(min=1) * width)
        ax.stairs(density.numpy(), edges.numpy(), fill=True, color="C0")
        ax.axhline(0.5, color="r", lw=0.6, ls=":")  # U(-1, 1)
        title = f"l = {l}"
        if small_fields is not None and l in set(small_fields.layer):
            share = float(small_fields.loc[small_fields.layer == l, "mean"].iloc[-1])
            title += f", |h| < 0.1: {share:.0%}"
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"P(S_l) at t = {time:g} (dotted: U(-1, 1))", fontsize=9)
    fig.tight_layout()
    return fig


def plot_aging(frame: pd.DataFrame, quantity: str, layer: int = 0) -> Figure:
    """A correlation against t for every measured t_w (aging, Fig. 2g, S2)."""
    rows = _rows(frame, quantity)
    rows = rows[rows.layer == layer]
    fig, ax = subplots(figsize=(5.5, 4))
    for t_w, r in rows.groupby("t_w"):
        ax.errorbar(r.t, r["mean"], yerr=r["sem"].fillna(0), lw=1, label=f"t_w = {t_w:g}")
    ax.set_xscale("log")
    which = "global" if layer == 0 else f"layer {layer}"
    ax.set(xlabel="t - t_w (MD time)", ylabel=f"{quantity}(t, t_w)", title=f"{quantity}, {which}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _mark_collapsed(ax: Axes, layers: pd.DataFrame) -> None:
    """Shade the layers whose `phase` is "collapsed" (`analysis.phases`)."""
    if "phase" not in layers:
        return
    for k, layer in enumerate(layers.layer[layers.phase == "collapsed"]):
        ax.axvspan(layer - 0.5, layer + 0.5, color="0.85", zorder=0, label="collapsed" if k == 0 else None)


def plot_q_profile(layers: pd.DataFrame, collapse_line: float | None = None) -> Figure:
    """q_l* (raw and self-normalised) against l with the 1/e line, <S_l^2>(t*) with the collapse line,
    the test-time overlaps (Fig. 3d), and the collapsed layers shaded (`analysis.phases`)."""
    fig, ax = subplots(figsize=(5, 4))
    _mark_collapsed(ax, layers)
    ax.errorbar(layers.layer, layers.q_star, yerr=layers.q_star_sem.fillna(0), marker="o", label="q_l* (training)")
    for column, style, label in (("q_star_normalised", dict(marker="o", mfc="none", ls="--"),
                                  "q_l* / sqrt(q_l^aa q_l^bb)"),
                                 ("s2_star", dict(marker="^", ls=":", color="0.4"), "<S_l^2>(t*)"),
                                 ("q_test_star", dict(marker="s"), "test-time representations")):
        if column in layers and layers[column].notna().any():
            ax.errorbar(layers.layer, layers[column], yerr=layers[f"{column}_sem"].fillna(0), label=label, **style)
    ax.axhline(INV_E, color="r", ls="--", lw=0.8, label="1/e (liquid below, self-normalised)")
    if collapse_line is not None:
        ax.axhline(collapse_line, color="0.4", ls="-.", lw=0.8, label=f"{collapse_line:.3g} (collapsed below, <S_l^2>)")
    ax.set(xlabel="layer l", ylabel="value at t*", title="liquid, solid and collapsed layers")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
