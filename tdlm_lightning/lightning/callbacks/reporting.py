"""The one callback that shows a Lightning run's reporters the state.

At the start of training (E(0) taken first at t = 0) and at the end of every integration chunk
it shows the simulation's view to the machine's reporters in their listed order (the machine
ends each chunk where one of them asks, and checkpoints their states).
"""

from __future__ import annotations

from typing import Any

import lightning as L

from tdlm_lightning.lightning.machine import ThermalMachine


class Reporting(L.Callback):
    """Runs `ThermalMachine.reporters` at every stop of its simulation."""

    def on_train_start(self, trainer: L.Trainer, pl_module: ThermalMachine) -> None:
        pl_module.simulation.start()
        pl_module.simulation.report(pl_module.reporters)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: ThermalMachine, *args: Any) -> None:
        pl_module.simulation.report(pl_module.reporters)
