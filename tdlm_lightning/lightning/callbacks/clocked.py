"""The base of every observer: measure at the MD steps of its own clock, once each; and the grids
of the two-time observables, which observers measuring at the same steps share."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import lightning as L

from tdlm_lightning.md.clock import EventClock, log_spaced_steps


def waiting_time_grids(total: int, points_per_decade: float,
                       waiting: Mapping[float, int]) -> dict[float, EventClock]:
    """The clock of the two-time observables: for each waiting time (MD step s), s plus the
    log-spaced steps up to t_max (`total`). Observers on the same grids measure at the same steps."""
    return {t_w: EventClock(s + k for k in log_spaced_steps(total - s, points_per_decade))
            for t_w, s in waiting.items()}


class ClockedObserver(L.Callback):
    """Calls `measure` at every step of `self.clock` (built in `setup`), including step 0.

    The machine asks `next_md_step` where to end its next integration chunk, so no MD step on
    the clock is skipped and none between clock steps costs Python work. The last measured step
    is checkpointed, so a resumed run does not measure a step twice.
    """

    clock: EventClock

    def __init__(self) -> None:
        self._last_measured = -1

    def measure(self, trainer: L.Trainer, machine: L.LightningModule) -> None:
        raise NotImplementedError

    def next_md_step(self, step: int) -> int | None:
        return self.clock.next_after(step)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._maybe_measure(trainer, pl_module)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        self._maybe_measure(trainer, pl_module)

    def _maybe_measure(self, trainer: L.Trainer, machine: L.LightningModule) -> None:
        step = machine.md_step
        if step in self.clock and step != self._last_measured:
            self.measure(trainer, machine)
            self._last_measured = step

    def state_dict(self) -> dict[str, Any]:
        return {"last_measured": self._last_measured}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._last_measured = state_dict["last_measured"]
