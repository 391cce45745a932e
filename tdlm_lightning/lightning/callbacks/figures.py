"""End-of-run figures, as PNG files in the run directory (written atomically) and on TensorBoard."""

from __future__ import annotations

import lightning as L
import torch
from matplotlib.figure import Figure

from tdlm_lightning.analysis.phases import COLLAPSE_THRESHOLD, SIZE_LINES
from tdlm_lightning.analysis.plots.run import (plot_aging, plot_cooling, plot_layer_curves, plot_mean_square,
                                               plot_q_profile, plot_small_fields, plot_spin_histograms,
                                               plot_teacher_overlap, plot_training)
from tdlm_lightning.analysis.run_summary import layer_profile
from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.lightning.callbacks.recorder import RunRecorder
from tdlm_lightning.lightning.sharding import whole_replicas
from tdlm_lightning.physics.observables import value_histogram

SPIN_BINS = 50
"""Bins of P(S_l) over [-1, 1] at the end of a run."""


def spin_histograms(machine: L.LightningModule) -> torch.Tensor:
    """Counts of every hidden layer's spins over [-1, 1], [L-1, SPIN_BINS], of every rank's
    replicas (a collective)."""
    counts = torch.stack([value_histogram(s, SPIN_BINS) for s in machine.state.spin_layers()])
    return whole_replicas(machine, counts.unsqueeze(0)).sum(dim=0)


class RunFigures(L.Callback):
    """Draws the training curves, <S_l^2>(t) and the cooling, the small fields, the per-layer
    correlations, the aging curves, q_l*, and P(S_l) at the end of the run."""

    def __init__(self, recorder: RunRecorder, spawn_t_w: float | None = None) -> None:
        self.recorder = recorder
        self.spawn_t_w = spawn_t_w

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

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        histograms = spin_histograms(pl_module)  # P(S_l) at t*, of every rank
        if not trainer.is_global_zero:
            return
        folder = self.recorder.run_dir.figures
        folder.mkdir(exist_ok=True)
        frame = self.recorder.table.frame()
        small = frame[(frame.quantity == "small_fields") & (frame.step == pl_module.md_step)]
        figures = {**self.figures(), "spin_histograms": plot_spin_histograms(histograms, pl_module.time, small)}
        for name, fig in figures.items():
            atomic_write(folder / f"{name}.png", lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
            for logger in trainer.loggers:
                experiment = getattr(logger, "experiment", None)
                if hasattr(experiment, "add_figure"):
                    experiment.add_figure(f"figures/{name}", fig, global_step=pl_module.md_step, close=False)
