"""A `Simulation` as a LightningModule: Lightning's loop runs it in chunks, its checkpoint holds it.

Each `training_step` integrates one chunk of MD steps up to the next step a reporter asks to see
(`Simulation.next_stop`) or t_max; `lightning.callbacks.reporting` shows the reporters the state
at the chunk's end. `trainer.global_step` counts chunks (the chunk's last update goes through
Lightning's optimizer wrapper); the simulation's `md_step` counts MD steps and is the x-axis of
every log. The checkpoint's entries are those of the simulation: the state and E(0) as the
module's state_dict, the integrator and its temperature schedule in Lightning's optimizer and
scheduler slots, the step and replica layout under "tdlm"; and each reporter's state under its
class name in "callbacks", where each observer's state has always been (they are taken out of
it on load, before Lightning matches that entry with the trainer's callbacks).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import lightning as L

from tdlm_lightning.md import LangevinOptimizer
from tdlm_lightning.simulation import Reporter, Simulation
from tdlm_lightning.simulation.sharding import Shards

__all__ = ["ThermalMachine"]


class ThermalMachine(L.LightningModule):
    """Trains `simulation` under a Trainer, stopping wherever one of `reporters` asks to."""

    def __init__(self, simulation: Simulation, reporters: Iterable[Reporter] = ()) -> None:
        super().__init__()
        self.save_hyperparameters(dict(simulation.settings))  # what a checkpoint must agree with
        self.automatic_optimization = False
        self.simulation = simulation
        self.tensors = simulation.tensors  # a submodule: the Trainer moves it to the device
        self.reporters = list(reporters)

    def setup(self, stage: str) -> None:
        """The trainer's processes as the simulation's layout; the boundaries from the datamodule."""
        trainer, simulation = self.trainer, self.simulation
        simulation.shards = Shards(trainer.global_rank, trainer.world_size,
                                   lambda tensor: trainer.strategy.reduce(tensor, reduce_op="mean"))
        if simulation.tensors.images is None and trainer.datamodule is not None:
            trainer.datamodule.setup(stage)
            simulation.set_boundaries(trainer.datamodule.data)

    def configure_optimizers(self) -> LangevinOptimizer | dict[str, Any]:
        """The integrator, and its temperature schedule in Lightning's scheduler slot (checkpointed
        with the run; the simulation steps it after every MD step)."""
        optimizer = self.simulation.make_optimizer()
        schedule = self.simulation.schedule
        return optimizer if schedule is None else {"optimizer": optimizer, "lr_scheduler": schedule}

    def training_step(self, batch: Any, batch_idx: int) -> None:
        simulation = self.simulation
        simulation.advance(simulation.next_stop(self.reporters) - simulation.md_step, last_update=self.optimizers())
        if simulation.md_step >= simulation.total_steps:
            self.trainer.should_stop = True

    # ------------------------------------------------------------------------- checkpoints
    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """The simulation's tensors under their own names (S, J_in, J_mid, J_out, initial_energy)."""
        return self.tensors.state_dict(*args, **kwargs)

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any:
        return self.tensors.load_state_dict(state_dict, strict=strict, assign=assign)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["tdlm"] = self.simulation.record()
        states = checkpoint.setdefault("callbacks", {})
        for reporter in self._stateful_reporters():
            if state := reporter.state_dict():
                states[type(reporter).__qualname__] = state

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.simulation.check_settings(checkpoint.get("hyper_parameters", {}))
        self.simulation.restore(checkpoint["tdlm"], checkpoint.get("state_dict", {}))
        states = checkpoint.get("callbacks", {})
        for reporter in self._stateful_reporters():
            state = states.pop(type(reporter).__qualname__, None)
            if state is not None:
                reporter.load_state_dict(state)

    def _stateful_reporters(self) -> list[Any]:
        """The reporters with a state of their own (not the Lightning callbacks, whose state Lightning keeps)."""
        return [r for r in self.reporters if hasattr(r, "load_state_dict") and not isinstance(r, L.Callback)]
