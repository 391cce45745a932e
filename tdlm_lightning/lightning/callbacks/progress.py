"""A progress bar that counts MD steps (not Lightning batches) and shows E/E0 and A."""

from __future__ import annotations

import sys

import lightning as L
from lightning.pytorch.callbacks import ProgressBar
from tqdm.auto import tqdm

from tdlm_lightning.simulation.reporters.recorder import RunRecorder


class MdProgressBar(ProgressBar):
    """tqdm over MD steps; the postfix carries the latest E/E0 and both test accuracies."""

    def __init__(self, recorder: RunRecorder) -> None:
        super().__init__()
        self.recorder = recorder
        self._enabled = True
        self._bar: tqdm | None = None

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._enabled and trainer.is_global_zero:
            self._bar = tqdm(total=pl_module.simulation.total_steps, initial=pl_module.simulation.md_step, unit="step",
                             desc="MD", dynamic_ncols=True, file=sys.stderr, smoothing=0.05)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self._bar is None:
            return
        self._bar.update(pl_module.simulation.md_step - self._bar.n)
        latest = self.recorder.table.latest
        postfix = {"E/E0": latest("energy_ratio"), "A_sign": latest("test_accuracy_sign"),
                   "A_tanh": latest("test_accuracy_tanh")}
        self._bar.set_postfix({k: f"{v:.3g}" for k, v in postfix.items() if v is not None}, refresh=False)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
