"""MD times as MD steps, log-spaced measurement times and the next-event clock that chunks the
integration.

Observers tell the machine which MD steps they want to see; the machine integrates straight
to the next such step, so steps with nothing to observe cost no Python work (as OpenMM's
reporters do).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable

import numpy as np


def md_steps(t: float, dt: float, key: str = "t") -> int:
    """The number of MD steps in MD time t; t must be a whole number of steps."""
    steps = round(t / dt)
    if steps < 0 or not math.isclose(steps * dt, t, rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(f"{key}={t} is not a non-negative whole number of steps of dt={dt}")
    return steps


def log_spaced_steps(n_steps: int, points_per_decade: float, include_zero: bool = True) -> list[int]:
    """Sorted unique integer steps 1, ..., n_steps spaced evenly in log10, plus 0 and n_steps.

    Small steps round onto the same integer and are merged, so the grid is dense (every step)
    at the start and `points_per_decade` per decade later on.
    """
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    if points_per_decade <= 0:
        raise ValueError(f"points_per_decade must be > 0, got {points_per_decade}")
    steps = {0} if include_zero else set()
    if n_steps >= 1:
        n_points = int(math.floor(math.log10(n_steps) * points_per_decade)) + 1
        exponents = np.arange(n_points) / points_per_decade
        steps.update(int(s) for s in np.unique(np.rint(10.0**exponents)) if s <= n_steps)
        steps.add(n_steps)
    return sorted(steps)


def log_time_index(t: float) -> int:
    """TensorBoard x-axis for aging curves: round(100 * log10 t), so 100 units = one decade."""
    return int(round(100 * math.log10(t)))


class EventClock:
    """A fixed, sorted set of MD steps; answers which one comes next."""

    def __init__(self, steps: Iterable[int]):
        self.steps = sorted(set(int(s) for s in steps))

    def __contains__(self, step: int) -> bool:
        i = bisect.bisect_left(self.steps, step)
        return i < len(self.steps) and self.steps[i] == step

    def next_after(self, step: int) -> int | None:
        """The first event step strictly after `step`, or None when none is left."""
        i = bisect.bisect_right(self.steps, step)
        return self.steps[i] if i < len(self.steps) else None
