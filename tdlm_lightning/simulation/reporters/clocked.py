"""The base of every measuring reporter: measure at the MD steps of its own clock, once each; and
the grids of the two-time observables, which reporters measuring at the same steps share."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from tdlm_lightning.md.clock import EventClock, log_spaced_steps
from tdlm_lightning.simulation.reporter import SimulationView


def waiting_time_grids(total: int, points_per_decade: float,
                       waiting: Mapping[float, int]) -> dict[float, EventClock]:
    """The clock of the two-time observables: for each waiting time (MD step s), s plus the
    log-spaced steps up to t_max (`total`). Reporters on the same grids measure at the same steps."""
    return {t_w: EventClock(s + k for k in log_spaced_steps(total - s, points_per_decade))
            for t_w, s in waiting.items()}


class ClockedReporter:
    """Calls `measure` at every step of `self.clock`, including step 0.

    The last measured step is part of its state, so a resumed run does not measure a step twice.
    """

    def __init__(self, clock: EventClock) -> None:
        self.clock = clock
        self._last_measured = -1

    def measure(self, view: SimulationView) -> None:
        raise NotImplementedError

    def next_step(self, step: int) -> int | None:
        return self.clock.next_after(step)

    def report(self, view: SimulationView) -> None:
        step = view.step
        if step in self.clock and step != self._last_measured:
            self.measure(view)
            self._last_measured = step

    def state_dict(self) -> dict[str, Any]:
        return {"last_measured": self._last_measured}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._last_measured = state_dict["last_measured"]
