"""End-of-run figures, as PNG files in the run directory (written atomically) and on TensorBoard."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from matplotlib.figure import Figure

from tdlm_lightning.analysis.phases import COLLAPSE_THRESHOLD, SIZE_LINES
from tdlm_lightning.analysis.plots.run import (plot_aging, plot_cooling, plot_layer_curves, plot_mean_square,
                                               plot_q_profile, plot_small_fields, plot_spin_histograms,
                                               plot_teacher_overlap, plot_training)
from tdlm_lightning.analysis.run_summary import layer_profile
from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.physics.observables import value_histogram
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.reporters.recorder import RunRecorder
from tdlm_lightning.simulation.sharding import whole_replicas

SPIN_BINS = 50
"""Bins of P(S_l) over [-1, 1] at the end of a run."""


def spin_histograms(view: SimulationView) -> torch.Tensor:
    """Counts of every hidden layer's spins over [-1, 1], [L-1, SPIN_BINS], of every rank's
    replicas (a collective)."""
    counts = torch.stack([value_histogram(s, SPIN_BINS) for s in view.state.spin_layers()])
    return whole_replicas(view.shards, counts.unsqueeze(0)).sum(dim=0)


class RunFigures:
    """Draws the training curves, <S_l^2>(t) and the cooling, the small fields, the per-layer
    correlations, the aging curves, q_l*, and P(S_l) at t_max (MD step `total_steps`); each
    figure also goes to every logger whose `experiment` has `add_figure` (TensorBoard's)."""

    def __init__(self, recorder: RunRecorder, total_steps: int, spawn_t_w: float | None = None,
                 loggers: Sequence[Any] = ()) -> None:
        self.recorder = recorder
        self.total_steps = total_steps
        self.spawn_t_w = spawn_t_w
        self.loggers = list(loggers)
        self._drawn_at: int | None = None

    def figures(self) -> dict[str, Figure]:
        frame = self.recorder.table.frame()
        figures = {"training": plot_training(frame)}
        measured = set(frame.quantity)
        if "S2" in measured:
            figures["S2_layers"] = plot_mean_square(frame, SIZE_LINES)
            figures["cooling"] = plot_cooling(frame, SIZE_LINES)
        if "small_fields" in measured:
            figures["small_fields_layers"] = plot_small_fields(frame)
        for quantity in ("c", "C"):
            if quantity in measured:
                for t_w in sorted(frame[frame.quantity == quantity].t_w.unique()):
                    figures[f"{quantity}_layers_tw{t_w:g}"] = plot_layer_curves(frame, quantity, t_w)
                figures[f"{quantity}_aging"] = plot_aging(frame, quantity)
        for quantity in ("R", "R_S"):  # a teacher scenario's teacher-student overlaps
            if quantity in measured:
                figures[f"{quantity}_layers"] = plot_teacher_overlap(frame, quantity)
        if self.spawn_t_w is not None and "q" in measured:
            for quantity in ("q", "q_normalised", "Q"):
                figures[f"{quantity}_layers_tw{self.spawn_t_w:g}"] = plot_layer_curves(frame, quantity,
                                                                                        self.spawn_t_w)
            figures["q_star_profile"] = plot_q_profile(layer_profile(frame, self.spawn_t_w), COLLAPSE_THRESHOLD)
        return figures

    def next_step(self, step: int) -> int | None:
        return self.total_steps if step < self.total_steps else None

    def report(self, view: SimulationView) -> None:
        if view.step < self.total_steps or view.step == self._drawn_at:
            return
        self._drawn_at = view.step
        histograms = spin_histograms(view)  # P(S_l) at t*, of every rank
        if view.shards.rank != 0:
            return
        folder = self.recorder.run_dir.figures
        folder.mkdir(exist_ok=True)
        frame = self.recorder.table.frame()
        small = frame[(frame.quantity == "small_fields") & (frame.step == view.step)]
        figures = {**self.figures(), "spin_histograms": plot_spin_histograms(histograms, view.time, small)}
        for name, fig in figures.items():
            atomic_write(folder / f"{name}.png", lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
            for logger in self.loggers:
                experiment = getattr(logger, "experiment", None)
                if hasattr(experiment, "add_figure"):
                    experiment.add_figure(f"figures/{name}", fig, global_step=view.step, close=False)
