"""End-of-run figures, as PNG files in the run directory and on TensorBoard."""

from __future__ import annotations

import lightning as L
import matplotlib.pyplot as plt

from tdlm_lightning.analysis.run_summary import layer_profile
from tdlm_lightning.lightning.callbacks.recorder import RunRecorder
from tdlm_lightning.io.plots import (plot_aging, plot_layer_curves, plot_mean_square, plot_q_profile,
                                     plot_teacher_overlap, plot_training)


class RunFigures(L.Callback):
    """Draws the training curves, <S_l^2>(t), the per-layer correlations, the aging curves and q_l*."""

    def __init__(self, recorder: RunRecorder, spawn_t_w: float | None = None) -> None:
        self.recorder = recorder
        self.spawn_t_w = spawn_t_w

    def figures(self) -> dict[str, plt.Figure]:
        frame = self.recorder.table.frame()
        figures = {"training": plot_training(frame)}
        measured = set(frame.quantity)
        if "S2" in measured:
            figures["S2_layers"] = plot_mean_square(frame)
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
            figures["q_star_profile"] = plot_q_profile(layer_profile(frame, self.spawn_t_w))
        return figures

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        folder = self.recorder.run_dir.figures
        folder.mkdir(exist_ok=True)
        for name, fig in self.figures().items():
            fig.savefig(folder / f"{name}.png", dpi=110)
            for logger in trainer.loggers:
                experiment = getattr(logger, "experiment", None)
                if hasattr(experiment, "add_figure"):
                    experiment.add_figure(f"figures/{name}", fig, global_step=pl_module.md_step, close=False)
            plt.close(fig)
