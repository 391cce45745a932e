"""Temperature protocols: the heat bath's kT as a function of the MD step, applied to a
`LangevinOptimizer`'s param groups in the pattern of `torch.optim.lr_scheduler`.

A `Protocol` is a pure function of the MD step n, so a run that restores its step continues the
same kT sequence exactly. `TemperatureSchedule` writes it into every param group's
``"temperature"`` (the optimizer re-reads it at every step); torch's LR schedulers act on
``"lr"`` only, hence this small class of the same shape (``step()``, ``state_dict()``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

from tdlm_lightning.md.clock import md_steps
from tdlm_lightning.md.hyper import real_number

__all__ = ["KINDS", "TIME_FIELDS", "Protocol", "TemperatureSchedule"]

KINDS = ("quench", "linear", "exponential", "stepped")
"""quench: T_start before step `start`, T_end from it on (start = 0: T_end throughout, the quench
of a random state into the bath); linear / exponential: from T_start at `start` to T_end at `end`,
linear in kT or in ln kT, constant outside; stepped: the exponential's staircase, `jumps` equal
factors at equal intervals, the last one at `end`."""
TIME_FIELDS = ("kind", "T_start", "t_start", "t_end", "jumps")
"""The arguments of `Protocol.from_times` besides T_end, dt and t_max."""


@dataclass(frozen=True)
class Protocol:
    """kT(n) of the heat bath at MD step n (k_B = 1); steps ``start`` <= ``end`` are MD steps.

    Validated on construction; an error starts with the offending field's name.
    """

    kind: str
    T_start: float
    T_end: float
    start: int = 0
    end: int = 0
    jumps: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("T_start", "T_end"):
            value = real_number(getattr(self, name), name)
            positive = self.kind in ("exponential", "stepped")
            if value < 0 or (positive and value == 0):
                raise ValueError(f"{name} must be {'> 0 (kT changes by factors)' if positive else '>= 0'} for "
                                 f"kind {self.kind!r}, got {value!r}")
            object.__setattr__(self, name, value)
        for name, low in (("start", 0), ("end", 0), ("jumps", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.kind != "quench" and self.end <= self.start:
            raise ValueError(f"end must be > start={self.start} for kind {self.kind!r}, got {self.end}")

    @classmethod
    def from_times(cls, kind: str, T_start: float | None, T_end: float, t_start: float, t_end: float | None, dt: float,
                   jumps: int = 1, t_max: float | None = None) -> Protocol:
        """The protocol of MD times t = step * dt (whole steps). ``T_start=None`` (quench only) is T_end;
        ``t_end=None`` is ``t_max``; quench does not use ``t_end``. Errors start with the argument's name."""
        if T_start is None and kind != "quench":
            raise ValueError(f"T_start must be set for kind {kind!r} (None: T_end, nothing to anneal from)")
        start = md_steps(real_number(t_start, "t_start"), dt, "t_start")
        if kind == "quench":
            return cls(kind, T_end if T_start is None else T_start, T_end, start, start, jumps)
        t_end = real_number(t_max if t_end is None else t_end, "t_end")
        if not t_start < t_end <= (math.inf if t_max is None else t_max):
            raise ValueError(f"t_end must lie in (t_start, t_max] = ({t_start}, {t_max}], got {t_end}")
        return cls(kind, T_start, T_end, start, md_steps(t_end, dt, "t_end"), jumps)

    @property
    def constant(self) -> bool:
        """Whether kT is the same at every step."""
        return self.T_start == self.T_end or (self.kind == "quench" and self.start == 0)

    @property
    def highest(self) -> float:
        """The highest kT the protocol reaches."""
        return self.T_end if self.constant else max(self.T_start, self.T_end)

    def temperature(self, step: int) -> float:
        """kT of the bath for the MD step from step ``step`` to ``step + 1``."""
        if step >= (self.start if self.kind == "quench" else self.end):
            return self.T_end
        if step <= self.start:
            return self.T_start
        if self.kind == "stepped":  # whole levels, by integer arithmetic: exact at the jumps
            fraction = ((step - self.start) * self.jumps // (self.end - self.start)) / self.jumps
        else:
            fraction = (step - self.start) / (self.end - self.start)
        if self.kind == "linear":
            return self.T_start + (self.T_end - self.T_start) * fraction
        return self.T_start * math.exp(math.log(self.T_end / self.T_start) * fraction)

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain values (a checkpoint's hyperparameters)."""
        return asdict(self)


class TemperatureSchedule:
    """Sets every param group's ``"temperature"`` to ``protocol.temperature(n)`` before MD step n.

    Call `step()` after each ``optimizer.step()``, as with an LR scheduler. It is made at
    ``last_step + 1`` (0 for a fresh run) and writes that step's kT at once; make the optimizer with
    ``temperature=protocol.temperature(0)`` so that its initial velocities are drawn at the bath's
    first kT. `state_dict()` holds the step, so a reload continues the same kT sequence.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, protocol: Protocol, last_step: int = -1) -> None:
        if not isinstance(protocol, Protocol):
            raise ValueError(f"protocol must be a Protocol, got {type(protocol).__name__}")
        self.optimizer = optimizer
        self.protocol = protocol
        self.last_step = last_step
        self.step()

    def step(self) -> None:
        """Advance one MD step and write its kT into the param groups."""
        self.last_step += 1
        self._apply()

    def _apply(self) -> None:
        temperature = self.protocol.temperature(self.last_step)
        for group in self.optimizer.param_groups:
            group["temperature"] = temperature

    def get_last_temperature(self) -> float:
        """The kT now in the param groups: the bath of the next MD step."""
        return self.protocol.temperature(self.last_step)

    def state_dict(self) -> dict[str, Any]:
        """The step reached and the protocol (plain values)."""
        return {"last_step": self.last_step, "protocol": self.protocol.as_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Continue from a saved step; a state saved with another protocol is refused."""
        if state_dict["protocol"] != self.protocol.as_dict():
            raise ValueError(f"the state was saved with protocol {state_dict['protocol']}, this schedule has "
                             f"{self.protocol.as_dict()}")
        self.last_step = state_dict["last_step"]
        self._apply()
